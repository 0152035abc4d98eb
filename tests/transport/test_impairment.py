"""Link impairment: exact delays on the tick grid, loss / duplication / jitter / reordering statistics
against their formulas, determinism across seeds, links, time sources and processes, parsing errors.

The statistical tests use fixed seeds, so they cannot flake; each bound is 4.5 standard errors
(two-sided p ~ 7e-6 for a fresh seed) and each test also checks that its bound is tight enough to
tell the right value from a plausible wrong one.
"""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import stats

from transport import udp_codec
from transport.can_codec import VehicleCanCodec
from transport.impairment import DEFAULT_REORDER_DELAY_S, ImpairedSender, ImpairmentSpec, LinkImpairment
from transport.impairment_models import GilbertElliott, Jitter
from transport.impairment_options import (LINK_MESSAGES, LINKS, build_link_impairments, impairments_from_dict,
                                          impairments_to_dict, link_name, parse_impairment_options)

Z = 4.5
TICK_NS = 10_000_000


def _drain(imp):
    """Every pending copy with its exact release time (ns), by stepping to each release in turn."""
    out = []
    while (t := imp.next_release_ns()) is not None:
        out.extend((item, t) for item in imp.due_ns(t))
    return out


def _lockstep(imp, n_ticks, dt_s=0.01):
    """Submit item k at tick k (time k * dt_s, as the processes compute it); item -> release ticks."""
    released = {}
    for k in range(n_ticks):
        imp.submit(k, k * dt_s)
        for item in imp.due(k * dt_s):
            released.setdefault(item, []).append(k)
    return released


def _binomial_ok(count, n, p):
    sd = math.sqrt(n * p * (1 - p))
    return abs(count - n * p) <= Z * sd, Z * sd


# --- the link table -------------------------------------------------------------------------------
def test_link_table_names_sender_dash_receiver_and_matches_the_dbc_and_the_datagrams():
    assert all(name == f"{s}-{r}" for name, (s, r) in LINKS.items())
    assert set(LINK_MESSAGES) == set(LINKS)
    codec = VehicleCanCodec()
    assert list(LINK_MESSAGES["ecu-plant"]) == codec.messages_sent_by("ECU")
    assert list(LINK_MESSAGES["plant-ecu"]) == codec.messages_sent_by("PLANT")
    assert LINK_MESSAGES["ecu-world"] == (udp_codec.EgoState.NAME,)
    assert LINK_MESSAGES["world-ecu"] == (udp_codec.ObjectList.NAME, udp_codec.PointCloud.NAME)   # ideal or LiDAR
    assert link_name("ecu", "plant") == "ecu-plant"
    with pytest.raises(ValueError, match="no link from 'plant' to 'world'.*ecu-plant, plant-ecu"):
        link_name("plant", "world")


def test_build_link_impairments_gives_each_sender_its_links_with_identity_where_unspecified():
    specs = {"ecu-plant": ImpairmentSpec(delay_s=0.3)}
    ecu = build_link_impairments(specs, 5, "ecu")
    assert sorted(ecu) == ["ecu-plant", "ecu-world"]
    assert ecu["ecu-plant"].spec.delay_s == 0.3 and ecu["ecu-plant"].link_name == "ecu-plant"
    assert ecu["ecu-world"].passthrough and ecu["ecu-world"].seed == 5
    assert sorted(build_link_impairments(specs, 5, "plant")) == ["plant-ecu"]
    with pytest.raises(ValueError, match="'recorder' sends on no link"):
        build_link_impairments(specs, 5, "recorder")
    with pytest.raises(ValueError, match="unknown link.*ecu-gnss"):
        build_link_impairments({"ecu-gnss": ImpairmentSpec()}, 5, "ecu")


# --- identity and exact delays ----------------------------------------------------------------------
@pytest.mark.parametrize("spec", [ImpairmentSpec(), ImpairmentSpec(preserve_order=True),
                                  ImpairmentSpec(reorder_delay_s=0.5)])
def test_identity_releases_every_item_at_its_submit_time_in_order(spec):
    imp = LinkImpairment(spec, 1, "plant-ecu")
    assert spec.is_identity and imp.passthrough
    assert imp.next_release_ns() is None
    for k in range(1000):
        t = k * 0.01
        assert imp.submit(("a", k), t) == 1 and imp.submit(("b", k), t) == 1
        assert imp.next_release_s() == pytest.approx(t, abs=1e-9) and imp.pending() == 2
        assert imp.due(t) == [("a", k), ("b", k)]
        assert imp.pending() == 0 and imp.next_release_ns() is None
    assert imp.stats() == {"submitted": 2000, "dropped": 0, "duplicated": 0, "reordered": 0,
                           "released": 2000, "out_of_order": 0, "pending": 0}


@pytest.mark.parametrize("ticks", [1, 7, 29, 30, 31, 100])
def test_a_fixed_delay_of_whole_ticks_is_exactly_that_many_ticks_at_10_ms(ticks):
    # delay ticks * 0.01 in floating point (0.29, 0.3, 0.31 are not exact binary numbers) and times
    # k * 0.01 as the processes compute them: the integer-ns comparison must never miss a tick.
    imp = LinkImpairment(ImpairmentSpec(delay_s=ticks * 0.01), 3, "ecu-plant")
    n = 20_000
    released = _lockstep(imp, n)
    assert all(released[k] == [k + ticks] for k in range(n - ticks))
    assert imp.pending() == ticks and imp.released == n - ticks


def test_delay_0_3_s_is_30_ticks_over_a_long_run_in_seconds_and_in_nanoseconds():
    for use_ns in (False, True):
        imp = LinkImpairment(ImpairmentSpec(delay_s=0.3), 3, "ecu-plant")
        late = []
        for k in range(200_000):                       # 2000 s of simulated time
            if use_ns:
                imp.submit_ns(k, k * TICK_NS)
                out = imp.due_ns(k * TICK_NS)
            else:
                imp.submit(k, k * 0.01)
                out = imp.due(k * 0.01)
            late.extend(k - item for item in out)
        assert set(late) == {30} and len(late) == 200_000 - 30


@pytest.mark.parametrize("delay_s, ticks", [(0.305, 31), (0.3000000001, 30), (0.300000001, 31), (0.0051, 1),
                                            (0.0049, 1), (1e-9, 1), (4e-10, 0)])
def test_a_delay_off_the_grid_releases_at_the_first_tick_at_or_after_it_rounded_to_the_ns(delay_s, ticks):
    imp = LinkImpairment(ImpairmentSpec(delay_s=delay_s), 3, "ecu-plant")
    released = _lockstep(imp, 500)
    assert all(released[k] == [k + ticks] for k in range(400))


def test_real_time_frames_release_each_item_at_the_first_call_at_or_after_its_due_time():
    # Real time: frames arrive irregularly (VM pauses); the first due() at or after submit + delay
    # must release the item, and no earlier one.
    rng = np.random.default_rng(11)
    gaps = rng.choice([10_000_000, 10_000_000, 10_000_000, 9_000_000, 13_000_000, 60_000_000], size=5000)
    times = np.cumsum(gaps).tolist()
    delay_ns = 123_456_789
    imp = LinkImpairment(ImpairmentSpec(delay_s=delay_ns / 1e9), 4, "ecu-world")
    release_at = {}
    for i, t in enumerate(times):
        imp.submit_ns(i, t)
        for item in imp.due_ns(t):
            release_at[item] = t
    for i, t in enumerate(times[:-20]):
        expected = next(u for u in times if u >= t + delay_ns)
        assert release_at[i] == expected


def test_time_must_not_go_backwards_and_ns_times_must_be_integers():
    imp = LinkImpairment(ImpairmentSpec(delay_s=0.1), 0, "ecu-plant")
    imp.submit_ns("a", 1_000)
    with pytest.raises(ValueError, match="ecu-plant: time went backwards \\(999 ns after 1000 ns\\)"):
        imp.due_ns(999)
    with pytest.raises(ValueError, match="must be an integer, got 1.5"):
        imp.submit_ns("b", 1.5)
    with pytest.raises(ValueError, match="must be finite"):
        imp.due(float("nan"))
    ident = LinkImpairment(ImpairmentSpec(), 0, "ecu-plant")
    ident.submit_ns("a", 5)
    with pytest.raises(ValueError, match="backwards"):
        ident.submit_ns("b", 4)


def test_constructor_arguments_are_checked():
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        LinkImpairment(ImpairmentSpec(), -1, "ecu-plant")
    with pytest.raises(ValueError, match="spec must be an ImpairmentSpec"):
        LinkImpairment({"delay_s": 0.1}, 1, "ecu-plant")
    with pytest.raises(ValueError, match="link_name must be a non-empty string"):
        LinkImpairment(ImpairmentSpec(), 1, "")


# --- loss ---------------------------------------------------------------------------------------------
def test_bernoulli_loss_rate_is_within_the_binomial_bound_and_zero_and_one_are_exact():
    n, p = 100_000, 0.05
    imp = LinkImpairment(ImpairmentSpec(loss_prob=p), 2024, "ecu-plant")
    copies = [imp.submit_ns(i, 0) for i in range(n)]
    lost = copies.count(0)
    ok, half_width = _binomial_ok(lost, n, p)
    assert ok, (lost, n * p, half_width)
    assert half_width < 0.1 * n * p                 # the bound can tell 5 % from 5.5 %
    assert imp.dropped == lost and set(copies) == {0, 1} and imp.pending() == n - lost
    # No run of losses longer than a Bernoulli process makes likely (bursty loss would fail this).
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, np.array(copies) == 0, 0])))[::2]
    assert runs.mean() == pytest.approx(1 / (1 - p), rel=0.05)
    for p_edge, lost_edge in ((0.0, 0), (1.0, 5000)):
        e = LinkImpairment(ImpairmentSpec(loss_prob=p_edge, jitter="normal:0.01"), 1, "ecu-plant")
        assert sum(e.submit_ns(i, 0) == 0 for i in range(5000)) == lost_edge


def test_with_one_seed_more_loss_drops_a_superset_and_leaves_the_other_delays_alone():
    # Common random numbers: a loss sweep at a fixed seed changes nothing but the loss.
    results = {}
    for p in (0.02, 0.1, 0.3):
        imp = LinkImpairment(ImpairmentSpec(delay_s=100.0, jitter="exponential:0.05", loss_prob=p), 8, "world-ecu")
        copies = [imp.submit_ns(i, i * TICK_NS) for i in range(5000)]
        results[p] = ({i for i, c in enumerate(copies) if c == 0}, {i: t - i * TICK_NS for i, t in _drain(imp)})
    (l1, d1), (l2, d2), (l3, d3) = results[0.02], results[0.1], results[0.3]
    assert l1 < l2 < l3
    assert all(d3[i] == d1[i] == d2[i] for i in d3)
    assert len(set(d3.values())) > 0.95 * len(d3) > 3000   # the delays really are random


def _ge_run(ge, n, seed):
    imp = LinkImpairment(ImpairmentSpec(gilbert_elliott=ge), seed, "plant-ecu")
    lost = np.fromiter((imp.submit_ns(None, 0) == 0 for _ in range(n)), dtype=bool, count=n)
    assert imp.dropped == lost.sum()
    return lost


def _loss_and_burst_estimates(lost, n_batches=100):
    """Mean loss and mean burst length with standard errors from batch means (ratio estimator)."""
    starts = lost & ~np.r_[False, lost[:-1]]
    lb = lost.reshape(n_batches, -1).sum(axis=1).astype(float)
    sb = starts.reshape(n_batches, -1).sum(axis=1).astype(float)
    size = lost.size / n_batches
    loss = lb.sum() / lost.size
    loss_se = (lb / size).std(ddof=1) / math.sqrt(n_batches)
    burst = lb.sum() / sb.sum()
    burst_se = math.sqrt(((lb - burst * sb) ** 2).sum() / (n_batches * (n_batches - 1))) / sb.mean()
    return loss, loss_se, burst, burst_se


@pytest.mark.parametrize("ge, seed", [(GilbertElliott(0.01, 0.3, 0.0, 0.8), 101),
                                      (GilbertElliott(0.02, 0.25), 202),
                                      (GilbertElliott(0.05, 0.4, 0.02, 0.6), 303)])
def test_gilbert_elliott_mean_loss_and_mean_burst_length_match_the_formulas(ge, seed):
    lost = _ge_run(ge, 400_000, seed)
    loss, loss_se, burst, burst_se = _loss_and_burst_estimates(lost)
    assert abs(loss - ge.mean_loss) <= Z * loss_se, (loss, ge.mean_loss, loss_se)
    assert abs(burst - ge.mean_burst_length) <= Z * burst_se, (burst, ge.mean_burst_length, burst_se)
    assert Z * loss_se < 0.1 * ge.mean_loss and Z * burst_se < 0.06 * ge.mean_burst_length
    # The losses really are bursty: a Bernoulli process of the same rate has far shorter bursts.
    assert burst > 1.15 / (1 - ge.mean_loss)
    if ge.loss_in_good > 0 or ge.loss_in_bad < 1:
        # ... and the general burst formula is needed: the pure Gilbert one, 1 / r, is far off here.
        assert abs(burst - ge.mean_bad_sojourn) > 10 * burst_se


def test_gilbert_elliott_formulas_in_closed_form():
    g = GilbertElliott(0.02, 0.25)
    assert g.stationary_bad == pytest.approx(0.02 / 0.27)
    assert g.mean_loss == pytest.approx(0.02 / 0.27)
    assert g.mean_burst_length == pytest.approx(4.0)             # pure Gilbert: 1 / r
    assert g.mean_bad_sojourn == pytest.approx(4.0)
    g = GilbertElliott(0.01, 0.3, 0.0, 0.8)
    assert g.mean_burst_length == pytest.approx(1 / (0.7 * 0.2 + 0.3))
    # Both states equally lossy: it is a Bernoulli process, bursts of 1 / (1 - p).
    assert GilbertElliott(0.1, 0.2, 0.3, 0.3).mean_burst_length == pytest.approx(1 / 0.7)
    assert GilbertElliott(0.0, 0.5, 0.0, 1.0).mean_burst_length == 0.0
    assert GilbertElliott(0.1, 0.5, 1.0, 1.0).mean_burst_length == math.inf


# --- duplication --------------------------------------------------------------------------------------
def test_duplication_rate_and_each_duplicate_has_its_own_delay_draw():
    n, p, std = 100_000, 0.1, 0.05
    imp = LinkImpairment(ImpairmentSpec(delay_s=1.0, jitter=f"normal:{std}", duplicate_prob=p), 77, "ecu-world")
    copies = [imp.submit_ns(i, 0) for i in range(n)]
    dups = copies.count(2)
    ok, half_width = _binomial_ok(dups, n, p)
    assert ok and half_width < 0.05 * n * p
    assert imp.duplicated == dups and set(copies) == {1, 2}
    seen = {}
    for item, t in _drain(imp):
        seen.setdefault(item, []).append(t)
    assert all(len(seen[i]) == copies[i] for i in range(n))
    # Two independent N(1, std^2) delays differ by |N(0, 2 std^2)|: half-normal, mean 2 std / sqrt(pi).
    # A shared draw would give 0, a correlation rho a mean smaller by sqrt(1 - rho).
    gap = np.array([abs(ts[1] - ts[0]) for ts in seen.values() if len(ts) == 2]) / 1e9
    ref = stats.halfnorm(0, std * math.sqrt(2))
    se = ref.std() / math.sqrt(len(gap))
    assert abs(gap.mean() - ref.mean()) <= Z * se and Z * se < 0.04 * ref.mean()
    assert stats.kstest(gap, ref.cdf).pvalue > 1e-5


def test_lost_messages_are_never_duplicated():
    imp = LinkImpairment(ImpairmentSpec(loss_prob=0.5, duplicate_prob=0.5), 9, "ecu-plant")
    copies = [imp.submit_ns(i, 0) for i in range(40_000)]
    ok, _ = _binomial_ok(copies.count(2), 40_000, 0.25)
    assert ok and imp.released == 0 and imp.pending() == copies.count(1) + 2 * copies.count(2)


# --- jitter -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("delay_s, jitter, dist, wrong", [
    (1.0, "normal:0.02", stats.norm(1.0, 0.02), stats.norm(1.0, 0.022)),
    (0.1, "uniform:-0.01,0.03", stats.uniform(0.09, 0.04), stats.uniform(0.09, 0.042)),
    (0.05, "exponential:0.01", stats.expon(0.05, 0.01), stats.expon(0.05, 0.011)),
])
def test_jitter_follows_its_distribution(delay_s, jitter, dist, wrong):
    n = 20_000
    spec = ImpairmentSpec(delay_s=delay_s, jitter=jitter)
    imp = LinkImpairment(spec, 5, "world-ecu")
    for i in range(n):
        imp.submit_ns(i, 0)
    delays = np.array([t for _item, t in _drain(imp)]) / 1e9
    assert abs(delays.mean() - dist.mean()) <= Z * dist.std() / math.sqrt(n)
    kurtosis = float(dist.stats("k")) + 3.0
    assert delays.std() == pytest.approx(dist.std(), rel=Z * math.sqrt((kurtosis - 1) / (4 * n)))
    assert spec.jitter.mean_s + delay_s == pytest.approx(dist.mean())
    assert spec.jitter.std_s == pytest.approx(dist.std())
    assert stats.kstest(delays, dist.cdf).pvalue > 1e-5
    assert stats.kstest(delays, wrong.cdf).pvalue < 1e-8            # the test can see a 10 % error


def test_normal_jitter_is_clipped_at_zero_added_delay():
    n = 20_000
    imp = LinkImpairment(ImpairmentSpec(jitter="normal:0.02"), 6, "plant-ecu")
    for i in range(n):
        imp.submit_ns(i, 5 * TICK_NS)
    delays = (np.array([t for _item, t in _drain(imp)]) - 5 * TICK_NS) / 1e9
    assert delays.min() == 0.0
    ok, _ = _binomial_ok(int((delays == 0).sum()), n, 0.5)
    assert ok
    assert stats.kstest(delays[delays > 0], stats.halfnorm(0, 0.02).cdf).pvalue > 1e-5


# --- reordering and preserve_order ------------------------------------------------------------------
def test_reordering_holds_back_the_configured_share_and_later_messages_overtake_it():
    n, p = 50_000, 0.1
    imp = LinkImpairment(ImpairmentSpec(reorder_prob=p, reorder_delay_s=0.025), 31, "ecu-plant")
    order, tick_of = [], {}
    for k in range(n):
        imp.submit_ns(k, k * TICK_NS)
        for item in imp.due_ns(k * TICK_NS):
            order.append(item)
            tick_of[item] = k
    held = {i for i in range(n) if tick_of.get(i) != i}           # the last few may still be in flight
    assert all(tick_of[i] == i + 3 for i in held if i < n - 3)     # 25 ms -> the tick at 30 ms
    assert imp.reordered == len(held) and imp.pending() == len(held - set(tick_of))
    ok, half_width = _binomial_ok(len(held), n, p)
    assert ok and half_width < 0.1 * n * p
    # A held message is overtaken unless the next two were held too.
    expected = sum(1 for i in held if i < n - 3 and not (i + 1 in held and i + 2 in held))
    max_seen, observed = -1, 0
    for item in order:
        observed += item < max_seen
        max_seen = max(max_seen, item)
    assert imp.out_of_order == observed == expected
    assert expected == pytest.approx(len(held) * (1 - p * p), rel=0.02)


def _free_and_preserved(spec_kw, n=5000, seed=12):
    """Release (item, ns) of the same submits with and without preserve_order; every release lies
    after the last submit, so the times seen are the exact scheduled ones."""
    out = []
    for preserve in (False, True):
        imp = LinkImpairment(ImpairmentSpec(delay_s=100.0, preserve_order=preserve, **spec_kw), seed, "plant-ecu")
        for i in range(n):
            imp.submit_ns(i, i * TICK_NS)
        out.append((imp, _drain(imp)))
    return out


def test_jitter_reorders_a_link_unless_order_is_preserved():
    (free_imp, free), (kept_imp, kept) = _free_and_preserved({"jitter": "normal:0.03"})
    assert free_imp.out_of_order > 1000 and kept_imp.out_of_order == 0
    assert [i for i, _t in free] != list(range(5000))
    assert [i for i, _t in kept] == list(range(5000))
    # With order preserved, each message leaves at the later of its own release time and the one before.
    free_t = dict(free)
    assert [t for _i, t in kept] == np.maximum.accumulate([free_t[i] for i in range(5000)]).tolist()


def test_preserve_order_keeps_duplicates_in_order_too():
    (_f, free), (kept_imp, kept) = _free_and_preserved({"jitter": "uniform:-0.05,0.05", "duplicate_prob": 0.2})
    items = [i for i, _t in kept]
    assert items == sorted(items) and len(items) == len(free) > 5800
    assert kept_imp.out_of_order == 0 and np.all(np.diff([t for _i, t in kept]) >= 0)


# --- determinism --------------------------------------------------------------------------------------
RICH = ImpairmentSpec(delay_s=0.05, jitter="normal:0.01", gilbert_elliott="ge:0.05,0.3,0.01,0.7",
                      duplicate_prob=0.05, reorder_prob=0.05, reorder_delay_s=0.03)


def _trace(seed, link, spec=RICH, n=3000):
    """What happened to each message: copies scheduled and, per tick, what was released."""
    imp = LinkImpairment(spec, seed, link)
    copies, releases = [], []
    for k in range(n):
        copies.append(imp.submit(k, k * 0.01))
        releases.append(tuple(imp.due(k * 0.01)))
    return copies, releases, imp.stats()


def test_the_same_seed_and_link_give_identical_outcomes_and_other_seeds_or_links_do_not():
    a = _trace(42, "ecu-plant")
    assert _trace(42, "ecu-plant") == a
    for other in (_trace(43, "ecu-plant"), _trace(42, "plant-ecu"), _trace(42, "ecu-world")):
        assert other[0] != a[0] and other[1] != a[1]
    c = a[2]
    assert c["dropped"] > 0 and c["duplicated"] > 0 and c["reordered"] > 0 and c["out_of_order"] > 0


def test_outcomes_do_not_depend_on_where_the_times_come_from():
    # Lockstep times k * 10 ms against irregular real-time frames: the same fates and the same delays.
    rng = np.random.default_rng(3)
    irregular = np.cumsum(rng.integers(1_000_000, 60_000_000, size=4000)).tolist()
    lockstep = [k * TICK_NS for k in range(4000)]
    results = []
    for times in (lockstep, irregular):
        spec = ImpairmentSpec(delay_s=1000.0, jitter="exponential:0.02", loss_prob=0.1, duplicate_prob=0.1,
                              reorder_prob=0.1)
        imp = LinkImpairment(spec, 99, "world-ecu")
        copies = [imp.submit_ns(i, t) for i, t in enumerate(times)]
        delays = sorted((i, t - times[i]) for i, t in _drain(imp))
        results.append((copies, delays))
    assert results[0] == results[1]


_CHILD = """
import json, sys
from transport.impairment import ImpairmentSpec, LinkImpairment
spec = ImpairmentSpec.from_dict(json.loads(sys.argv[1]))
imp = LinkImpairment(spec, 1234, "world-ecu")
out = [imp.submit(k, k * 0.01) for k in range(300)] + [len(imp.due(k * 0.01)) for k in range(300, 400)]
print(json.dumps(out))
"""


def test_outcomes_are_the_same_in_other_processes_whatever_their_hash_seed():
    imp = LinkImpairment(RICH, 1234, "world-ecu")
    expected = [imp.submit(k, k * 0.01) for k in range(300)] + [len(imp.due(k * 0.01)) for k in range(300, 400)]
    for hash_seed in ("0", "4242"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        res = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(RICH.to_dict())], env=env,
                             capture_output=True, text=True, timeout=60, check=True)
        assert json.loads(res.stdout) == expected


# --- invariants over random specs and call sequences --------------------------------------------------
@st.composite
def specs(draw):
    jitter = draw(st.sampled_from(["none", "uniform:-0.02,0.03", "normal:0.01", "exponential:0.015"]))
    kw = {"delay_s": draw(st.sampled_from([0.0, 0.01, 0.025, 0.3])), "jitter": jitter,
          "duplicate_prob": draw(st.sampled_from([0.0, 0.3]))}
    if draw(st.booleans()):
        kw["gilbert_elliott"] = GilbertElliott(0.2, 0.4, 0.05, 0.7)
    else:
        kw["loss_prob"] = draw(st.sampled_from([0.0, 0.2, 1.0]))
    if draw(st.booleans()):
        kw["preserve_order"] = True
    else:
        kw["reorder_prob"] = draw(st.sampled_from([0.0, 0.3]))
        kw["reorder_delay_s"] = draw(st.sampled_from([0.005, 0.04]))
    return ImpairmentSpec(**kw)


@settings(max_examples=150, deadline=None)
@given(spec=specs(), seed=st.integers(0, 2 ** 40),
       ops=st.lists(st.tuples(st.booleans(), st.integers(0, 30_000_000)), min_size=1, max_size=120))
def test_nothing_is_lost_or_invented_and_nothing_leaves_early(spec, seed, ops):
    imp = LinkImpairment(spec, seed, "ecu-plant")
    now, submitted_at, copies_of, released = 0, {}, {}, []
    min_delay_ns = round(max(0.0, spec.delay_s + spec.jitter.min_s) * 1e9)
    exact = spec.jitter.kind == "none" and spec.reorder_prob == 0.0
    for is_submit, dt in ops:
        now += dt
        if is_submit:
            i = len(submitted_at)
            submitted_at[i] = now
            copies_of[i] = imp.submit_ns(i, now)
            assert copies_of[i] in (0, 1, 2)
        for item in imp.due_ns(now):
            assert now >= submitted_at[item] + min_delay_ns
            released.append((item, now))
    for item in imp.due_ns(now + 10 ** 12):
        released.append((item, None))
    per_item = {}
    for item, _t in released:
        per_item[item] = per_item.get(item, 0) + 1
    assert per_item == {i: c for i, c in copies_of.items() if c}
    s = imp.stats()
    assert s["submitted"] == len(copies_of) and s["pending"] == 0 and s["released"] == len(released)
    assert s["dropped"] == list(copies_of.values()).count(0)
    assert s["duplicated"] == list(copies_of.values()).count(2)
    if spec.preserve_order or spec.is_identity or not spec.is_random:
        assert [i for i, _t in released] == sorted(i for i, _t in released) and s["out_of_order"] == 0
    if exact:
        # Released at the first due() at or after submit + delay (both copies of a duplicate alike).
        due_times = np.cumsum([dt for _s, dt in ops]).tolist()     # every op ends with a due() call
        delay_ns = round(spec.delay_s * 1e9)
        for item, t in released:
            assert t == next((u for u in due_times if u >= submitted_at[item] + delay_ns), None)
    if spec.is_identity:
        assert all(t == submitted_at[i] for i, t in released)


# --- parsing and configuration ------------------------------------------------------------------------
def test_parse_options_builds_one_spec_per_named_link():
    specs_ = parse_impairment_options(
        delay=["ecu-plant=0.3", "world-ecu=0.05"], jitter=["ecu-plant=normal:0.02", "plant-ecu=uniform:0,0.004"],
        loss=["ecu-plant=0.05", "world-ecu=ge:0.01,0.3,0.0,0.8", "ecu-world=ge:0.02,0.5"],
        duplicate=["plant-ecu=0.01"], reorder=["world-ecu=0.1,0.06", "ecu-world=0.01"],
        preserve_order=["plant-ecu"])
    assert specs_ == {
        "ecu-plant": ImpairmentSpec(delay_s=0.3, jitter=Jitter("normal", (0.02,)), loss_prob=0.05),
        "plant-ecu": ImpairmentSpec(jitter=Jitter("uniform", (0.0, 0.004)), duplicate_prob=0.01, preserve_order=True),
        "world-ecu": ImpairmentSpec(delay_s=0.05, gilbert_elliott=GilbertElliott(0.01, 0.3, 0.0, 0.8),
                                    reorder_prob=0.1, reorder_delay_s=0.06),
        "ecu-world": ImpairmentSpec(gilbert_elliott=GilbertElliott(0.02, 0.5, 0.0, 1.0), reorder_prob=0.01,
                                    reorder_delay_s=DEFAULT_REORDER_DELAY_S),
    }
    assert parse_impairment_options() == {} == parse_impairment_options(delay=None, loss=None, preserve_order=None)
    assert specs_["ecu-plant"].describe() == "delay 0.3 s, jitter normal:0.02, loss 5%"


@pytest.mark.parametrize("kw, message", [
    ({"delay": ["ecu-plant=-0.1"]}, "--delay 'ecu-plant=-0.1': delay_s must be a finite number in [0, 86400], got -0.1"),
    ({"delay": ["ecu-plant=abc"]}, "--delay 'ecu-plant=abc': 'abc' is not a number"),
    ({"delay": ["ecu-plant=nan"]}, "--delay 'ecu-plant=nan': delay_s must be a finite number"),
    ({"delay": ["ecu-plant"]}, "--delay 'ecu-plant': expected LINK=VALUE"),
    ({"delay": ["ecu-plant=0.1", "ecu-plant=0.2"]}, "--delay 'ecu-plant=0.2': --delay for link ecu-plant is given twice"),
    ({"jitter": ["ecu-plant=gauss:0.1"]}, "--jitter 'ecu-plant=gauss:0.1': unknown jitter distribution 'gauss'; use one "
                                          "of none, uniform:LOW_S,HIGH_S, normal:STD_S, exponential:MEAN_S"),
    ({"jitter": ["ecu-plant=normal:-0.01"]}, "--jitter 'ecu-plant=normal:-0.01': jitter normal STD_S must be a finite "
                                             "number in (0, 86400], got -0.01"),
    ({"jitter": ["ecu-plant=uniform:0.1"]}, "--jitter 'ecu-plant=uniform:0.1': jitter uniform takes 2 parameter(s)"),
    ({"jitter": ["ecu-plant=uniform:0.1,0.05"]}, "jitter uniform needs LOW_S < HIGH_S, got 0.1, 0.05"),
    ({"jitter": ["ecu-plant=normal"]}, "--jitter 'ecu-plant=normal': jitter normal needs parameters: normal:STD_S"),
    ({"loss": ["ecu-plant=1.5"]}, "--loss 'ecu-plant=1.5': loss_prob must be a finite number in [0, 1], got 1.5"),
    ({"loss": ["ecu-plant=ge:0.1,0.2,0.3"]}, "--loss 'ecu-plant=ge:0.1,0.2,0.3': Gilbert-Elliott loss takes 2 or 4 values"),
    ({"loss": ["ecu-plant=ge:0.1,0"]}, "--loss 'ecu-plant=ge:0.1,0': p_bad_to_good must be a finite number in (0, 1]"),
    ({"loss": ["ecu-plant=gex:0.1,0.2"]}, "--loss 'ecu-plant=gex:0.1,0.2': Gilbert-Elliott loss is written ge:"),
    ({"loss": ["ecu-plant=0.1", "ecu-plant=ge:0.1,0.2"]}, "--loss for link ecu-plant is given twice"),
    ({"duplicate": ["plant-ecu=-1"]}, "--duplicate 'plant-ecu=-1': duplicate_prob must be a finite number in [0, 1]"),
    ({"reorder": ["plant-ecu=0.1,0"]}, "--reorder 'plant-ecu=0.1,0': reorder_prob=0.1 needs reorder_delay_s > 0"),
    ({"reorder": ["plant-ecu=0.1,x"]}, "--reorder 'plant-ecu=0.1,x': 'x' is not a number"),
    ({"reorder": ["plant-ecu=0.1"], "preserve_order": ["plant-ecu"]},
     "--reorder plant-ecu=0.1 / --preserve-order plant-ecu: reorder_prob=0.1 and preserve_order exclude each other"),
    ({"preserve_order": ["plant-world"]}, "--preserve-order 'plant-world': unknown link 'plant-world'"),
])
def test_parse_errors_name_the_option_and_the_value(kw, message):
    with pytest.raises(ValueError) as err:
        parse_impairment_options(**kw)
    assert message in str(err.value)


def test_an_unknown_link_is_refused_with_the_list_of_links():
    with pytest.raises(ValueError, match=r"--loss 'ecu-plnat=0.1': unknown link 'ecu-plnat'; "
                                         r"the links are ecu-plant, plant-ecu, ecu-world, world-ecu"):
        parse_impairment_options(loss=["ecu-plnat=0.1"])


def test_spec_validation_names_the_field_and_the_value():
    with pytest.raises(ValueError, match="either Bernoulli loss .loss_prob=0.1. or Gilbert-Elliott loss"):
        ImpairmentSpec(loss_prob=0.1, gilbert_elliott="ge:0.1,0.2")
    with pytest.raises(ValueError, match="preserve_order must be true or false, got 'yes'"):
        ImpairmentSpec(preserve_order="yes")
    with pytest.raises(ValueError, match="delay_s must be a number, got True"):
        ImpairmentSpec(delay_s=True)
    with pytest.raises(ValueError, match="jitter kind must be one of none, uniform, normal, exponential, got 'pareto'"):
        Jitter("pareto", (1.0,))
    with pytest.raises(ValueError, match=r"reorder_delay_s must be a finite number in \[0, 86400\], got 1000000.0"):
        ImpairmentSpec(reorder_delay_s=1e6)


@settings(max_examples=100, deadline=None)
@given(spec=specs())
def test_spec_to_dict_survives_json_and_comes_back_equal(spec):
    d = json.loads(json.dumps(spec.to_dict()))
    assert ImpairmentSpec.from_dict(d) == spec
    both = {"ecu-plant": spec, "world-ecu": ImpairmentSpec(delay_s=0.1)}
    assert impairments_from_dict(json.loads(json.dumps(impairments_to_dict(both)))) == both


def test_from_dict_refuses_unknown_keys_and_links():
    with pytest.raises(ValueError, match="unknown impairment key.s. 'delay'; the keys are delay_s, jitter"):
        ImpairmentSpec.from_dict({"delay": 0.3})
    with pytest.raises(ValueError, match="gilbert_elliott: .*the keys are p_good_to_bad"):
        ImpairmentSpec.from_dict({"gilbert_elliott": {"p": 0.1}})
    with pytest.raises(ValueError, match="impairment of link ecu-plant: loss_prob must be"):
        impairments_from_dict({"ecu-plant": {"loss_prob": 2}})
    with pytest.raises(ValueError, match="impairment of unknown link 'ecu-gnss'; the links are"):
        impairments_from_dict({"ecu-gnss": {}})
    assert ImpairmentSpec.from_dict({}) == ImpairmentSpec()


# --- the sending side -----------------------------------------------------------------------------------
def test_impaired_sender_transmits_at_release_ticks_so_sent_counts_follow_the_wire():
    wire, sent = [], {"SteeringCommand": 0}

    def transmit(item, wire_ns):
        wire.append((item, wire_ns))
        sent[item[0]] += 1

    out = ImpairedSender(LinkImpairment(ImpairmentSpec(delay_s=0.3), 0, "ecu-plant"), transmit)
    sent_after_tick = []
    for k in range(100):
        if k < 50:
            assert out.send(("SteeringCommand", k), k * TICK_NS) == 1
        else:
            out.pump(k * TICK_NS)                       # nothing new, but held frames still leave
        sent_after_tick.append(sent["SteeringCommand"])
    assert wire == [(("SteeringCommand", k), (k + 30) * TICK_NS) for k in range(50)]
    assert sent_after_tick == [max(0, min(50, k - 29)) for k in range(100)]
    ident = ImpairedSender(LinkImpairment(ImpairmentSpec(), 0, "ecu-plant"), transmit)
    assert ident.send(("SteeringCommand", "now"), 7) == 1 and wire[-1] == (("SteeringCommand", "now"), 7)
