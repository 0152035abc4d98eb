"""The kernel's netem against the rig's own impairment of the same delay (issue 13), on a small sample.

Runs ``benchmarks/netem_vs_impairment.py`` on the host, which boots ``rig vcan-run`` (Debian's
User-Mode Linux kernel, the only kernel here with ``sch_netem``), measures there the world -> ECU
ObjectList link with the rig's impairment and with netem (``baseline``, ``d20``, ``d50j10``; both
read orders), and writes the statistics and its tolerance checks as JSON. 80 object lists per
case, path and order, one block per path (about 1.5 min, boot included, measured on a 2-CPU host
with a load average of 7); the benchmark's default is 400 in blocks of 100.

Skips, saying why, when the UML kernel, its ``sch_netem`` / ``sch_prio`` / ``cls_u32`` modules or
``tc`` are missing. The figures are printed (``pytest -s`` shows them).
"""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from rig.vcan_vm import VcanVmError, find_uml

REPO = Path(__file__).resolve().parents[2]
HARNESS = REPO / "benchmarks" / "netem_vs_impairment.py"
COUNT = 80
TIMEOUT_S = 420   # the harness's own rig vcan-run timeout is shorter; this one is only the backstop


def _harness():
    spec = importlib.util.spec_from_file_location("netem_vs_impairment", HARNESS)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


nvi = _harness()


def _prerequisites_or_skip() -> None:
    try:
        setup = find_uml()
    except VcanVmError as exc:
        pytest.skip(f"no UML kernel here: {exc}")
    try:
        nvi.module_paths(setup.version)
        nvi._tc()
    except nvi.MeasurementError as exc:
        pytest.skip(f"cannot run netem in the UML kernel: {exc}")


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    _prerequisites_or_skip()
    out = tmp_path_factory.mktemp("netem") / "analysis.json"
    p = subprocess.run([sys.executable, str(HARNESS), "--count", str(COUNT), "--block", str(COUNT),
                        "--json", str(out)], cwd=REPO, capture_output=True, text=True,
                       stdin=subprocess.DEVNULL, timeout=TIMEOUT_S)
    print(p.stdout)
    assert p.returncode in (0, 1) and out.exists(), (
        f"the harness exited {p.returncode} (2: it could not measure)\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return json.loads(out.read_text())


def _case(an: dict, order: str, case: str) -> dict:
    return next(c for c in an["cases"] if c["order"] == order and c["case"] == case)


def test_every_case_was_measured_on_both_paths_in_both_orders(measured):
    got = {(c["order"], c["case"]) for c in measured["cases"]}
    assert got == {(o, name) for o in nvi.ORDERS for name, _d, _j in nvi.CASES}
    for c in measured["cases"]:
        for p in nvi.PATHS:
            assert c["paths"][p]["sent"] == COUNT, (c["order"], c["case"], p)
    # a block the guest was starved through (one host process; a loaded CI machine starved one past
    # its cap once: 78 of 80 sent) is measured again, and the report names it
    for r in measured["meta"].get("remeasured", []):
        assert r["starved"] and r["path"] in nvi.PATHS, r


def test_both_ways_really_delay(measured):
    """Not a vacuous agreement: netem held the datagrams D on the wire, and the rig's pump released
    them D after their frame (20 ms: exactly two frames)."""
    for order in nvi.ORDERS:
        c = _case(measured, order, "d20")
        assert c["paths"]["netem"]["wire"]["median"] == pytest.approx(20.0, abs=1.0)
        assert c["paths"]["rig"]["release"]["median"] == 20.0
        assert c["paths"]["rig"]["wire"]["median"] < 1.0       # the rig's datagram is not held by the kernel
        j = _case(measured, order, "d50j10")
        assert j["paths"]["netem"]["wire"]["p90"] - j["paths"]["netem"]["wire"]["p10"] > 15.0   # 25.6 for N(50, 10)


def test_netem_and_the_rig_agree_within_the_stated_tolerance(measured):
    failed = [f"{k['check']} = {k['value']} (limit {k['limit']})" for k in measured["checks"] if not k["ok"]]
    for k in measured["checks"]:
        print(f"{'ok  ' if k['ok'] else 'FAIL'} {k['check']}: {k['value']} (limit {k['limit']})")
    assert not failed, "netem and the rig's impairment disagree beyond the tolerance:\n" + "\n".join(failed)
