"""Link impairment on the sending side: delay, jitter, loss, duplication, reordering (the rig's netem).

These kernels have no netem, so the rig impairs its own links. A :class:`LinkImpairment` sits in
front of one link's wire: the sender *submits* every message it produces and *transmits* only what
comes out of :meth:`LinkImpairment.due`. It is pure (no I/O, no clock of its own) and seeded, and
it never looks at where its time values come from, so the same seed and the same sequence of
submits give the same outcomes in lockstep (simulated time ``k * dt``) and in real time (the
frame's nominal time from CLOCK_MONOTONIC). Full description: ``docs/impairment.md``.

Per submitted message, in this order:

1. **loss** -- Bernoulli with probability ``loss_prob``, or the Gilbert-Elliott two-state Markov
   chain: the state moves first (good -> bad with ``p_good_to_bad``, bad -> good with
   ``p_bad_to_good``), then the message is lost with ``loss_in_good`` or ``loss_in_bad`` of the new
   state (netem's ``gemodel`` order). A lost message is never duplicated.
2. **delay** -- ``delay_s + J`` with J drawn from the jitter distribution, clipped at zero (a
   message never leaves before it was submitted), rounded to the nearest nanosecond.
3. **reordering** -- with ``reorder_prob`` the copy is held back by a further ``reorder_delay_s``,
   so that messages submitted after it overtake it.
4. **duplication** -- with ``duplicate_prob`` a second copy is scheduled with its own delay draw
   and its own reordering draw.

``preserve_order`` makes each copy leave no earlier than the copy scheduled before it, so jitter
cannot reorder a link (a FIFO queue behind a variable delay); without it, jitter larger than the
gap between two messages reorders them, as netem does.

Release rule: a copy scheduled at ``submit_ns + delay_ns`` is returned by the first ``due(now)``
with ``now >= release`` -- compared in integer nanoseconds, so in lockstep at 10 ms ticks a 0.3 s
delay is exactly 30 ticks. Copies due together come out in release order, ties in submit order.

Randomness: one ``numpy`` PCG64 stream per link, from ``SeedSequence(seed, spawn_key=<blake2b of
the link name>)`` (never Python's per-process ``hash()``). Every submitted message consumes the
same fixed row of uniforms whatever happens to it, so the n-th message of a link always sees the
same draws: with one seed, raising ``loss_prob`` drops a superset of the messages and leaves the
delays of the rest unchanged (common random numbers across a sweep).

The jitter distributions and the Gilbert-Elliott model are in :mod:`transport.impairment_models`;
the link table, the command-line options and the ``config.json`` form in
:mod:`transport.impairment_options`.
"""
from __future__ import annotations

import hashlib
import heapq
import math
from dataclasses import dataclass
from typing import Any, Callable, Generic, Mapping, TypeVar

import numpy as np

from transport.impairment_models import MAX_DELAY_S, GilbertElliott, Jitter, check_number, check_probability

__all__ = ["DEFAULT_REORDER_DELAY_S", "ImpairedSender", "ImpairmentSpec", "LinkImpairment"]

T = TypeVar("T")

DEFAULT_REORDER_DELAY_S = 0.02   # two 100 Hz frames: the next message of a 100 Hz stream overtakes

_BLOCK = 1024                    # messages' worth of uniforms drawn at once
# Columns of the per-message row of uniforms. Fixed, so that message n always sees row n.
_U_STATE, _U_LOSS, _U_DUP, _U_JIT1, _U_REO1, _U_JIT2, _U_REO2 = range(7)
_ROW = 7
_NEVER = -(2 ** 63)


_SPEC_KEYS = ("delay_s", "jitter", "loss_prob", "gilbert_elliott", "duplicate_prob", "reorder_prob",
              "reorder_delay_s", "preserve_order")


@dataclass(frozen=True)
class ImpairmentSpec:
    """What one link does to its messages. All zero (the default) is the identity.

    ``jitter`` and ``gilbert_elliott`` also accept their text forms (``"normal:0.02"``,
    ``"ge:0.01,0.3,0,0.8"``). ``loss_prob`` and ``gilbert_elliott`` exclude each other, and so do
    ``reorder_prob`` and ``preserve_order``.
    """

    delay_s: float = 0.0
    jitter: Jitter = Jitter()
    loss_prob: float = 0.0                        # Bernoulli loss
    gilbert_elliott: GilbertElliott | None = None  # bursty loss instead
    duplicate_prob: float = 0.0
    reorder_prob: float = 0.0
    reorder_delay_s: float = DEFAULT_REORDER_DELAY_S
    preserve_order: bool = False

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "delay_s", check_number("delay_s", self.delay_s, 0.0, MAX_DELAY_S))
        if isinstance(self.jitter, str):
            set_(self, "jitter", Jitter.parse(self.jitter))
        elif not isinstance(self.jitter, Jitter):
            raise ValueError(f"jitter must be a Jitter or its text form, got {self.jitter!r}")
        if isinstance(self.gilbert_elliott, str):
            set_(self, "gilbert_elliott", GilbertElliott.parse(self.gilbert_elliott))
        elif self.gilbert_elliott is not None and not isinstance(self.gilbert_elliott, GilbertElliott):
            raise ValueError(f"gilbert_elliott must be a GilbertElliott, its text form or None, "
                             f"got {self.gilbert_elliott!r}")
        set_(self, "loss_prob", check_probability("loss_prob", self.loss_prob))
        set_(self, "duplicate_prob", check_probability("duplicate_prob", self.duplicate_prob))
        set_(self, "reorder_prob", check_probability("reorder_prob", self.reorder_prob))
        set_(self, "reorder_delay_s", check_number("reorder_delay_s", self.reorder_delay_s, 0.0, MAX_DELAY_S))
        if not isinstance(self.preserve_order, (bool, np.bool_)):
            raise ValueError(f"preserve_order must be true or false, got {self.preserve_order!r}")
        set_(self, "preserve_order", bool(self.preserve_order))
        if self.loss_prob > 0.0 and self.gilbert_elliott is not None:
            raise ValueError(f"give either Bernoulli loss (loss_prob={self.loss_prob!r}) or "
                             f"Gilbert-Elliott loss ({self.gilbert_elliott}), not both")
        if self.reorder_prob > 0.0 and self.reorder_delay_s == 0.0:
            raise ValueError(f"reorder_prob={self.reorder_prob!r} needs reorder_delay_s > 0 "
                             "(how long a reordered message is held back)")
        if self.reorder_prob > 0.0 and self.preserve_order:
            raise ValueError(f"reorder_prob={self.reorder_prob!r} and preserve_order exclude each other")

    @property
    def is_identity(self) -> bool:
        """True if every message leaves unchanged at the instant it is submitted."""
        return (self.delay_s == 0.0 and self.jitter.kind == "none" and self.loss_prob == 0.0
                and self.gilbert_elliott is None and self.duplicate_prob == 0.0 and self.reorder_prob == 0.0)

    @property
    def is_random(self) -> bool:
        """True if any outcome depends on the random stream (a fixed delay alone does not)."""
        return not (self.jitter.kind == "none" and self.loss_prob == 0.0 and self.gilbert_elliott is None
                    and self.duplicate_prob == 0.0 and self.reorder_prob == 0.0)

    @property
    def mean_loss(self) -> float:
        return self.gilbert_elliott.mean_loss if self.gilbert_elliott is not None else self.loss_prob

    def describe(self) -> str:
        """One line for the log, e.g. ``delay 0.3 s, jitter normal:0.02, loss 5%``."""
        if self.is_identity:
            return "no impairment"
        parts = []
        if self.delay_s:
            parts.append(f"delay {self.delay_s:g} s")
        if self.jitter.kind != "none":
            parts.append(f"jitter {self.jitter}")
        if self.loss_prob:
            parts.append(f"loss {100 * self.loss_prob:g}%")
        if self.gilbert_elliott is not None:
            ge = self.gilbert_elliott
            parts.append(f"Gilbert-Elliott loss {ge} (mean {100 * ge.mean_loss:.3g}%, "
                         f"bursts of {ge.mean_burst_length:.3g})")
        if self.duplicate_prob:
            parts.append(f"duplicate {100 * self.duplicate_prob:g}%")
        if self.reorder_prob:
            parts.append(f"reorder {100 * self.reorder_prob:g}% held back {self.reorder_delay_s:g} s")
        if self.preserve_order:
            parts.append("order preserved")
        return ", ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the run's ``config.json``; :meth:`from_dict` gives back an equal spec."""
        return {"delay_s": self.delay_s, "jitter": str(self.jitter), "loss_prob": self.loss_prob,
                "gilbert_elliott": None if self.gilbert_elliott is None else self.gilbert_elliott.to_dict(),
                "duplicate_prob": self.duplicate_prob, "reorder_prob": self.reorder_prob,
                "reorder_delay_s": self.reorder_delay_s, "preserve_order": self.preserve_order}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ImpairmentSpec":
        """Inverse of :meth:`to_dict`; missing keys take their defaults, unknown keys are an error."""
        if not isinstance(d, Mapping):
            raise ValueError(f"an impairment must be a mapping with keys {', '.join(_SPEC_KEYS)}, got {d!r}")
        unknown = sorted(set(d) - set(_SPEC_KEYS))
        if unknown:
            raise ValueError(f"unknown impairment key(s) {', '.join(map(repr, unknown))}; "
                             f"the keys are {', '.join(_SPEC_KEYS)}")
        kw = dict(d)
        ge = kw.get("gilbert_elliott")
        if isinstance(ge, Mapping):
            try:
                kw["gilbert_elliott"] = GilbertElliott(**ge)
            except TypeError as exc:
                raise ValueError(f"gilbert_elliott: {exc}; the keys are p_good_to_bad, p_bad_to_good, "
                                 "loss_in_good, loss_in_bad") from exc
        return cls(**kw)


def _link_spawn_key(link: str) -> tuple[int, int]:
    """Two 32-bit words from BLAKE2b of the link name: stable across processes, runs and machines."""
    digest = hashlib.blake2b(link.encode("utf-8"), digest_size=8, person=b"vve-rig-link").digest()
    return int.from_bytes(digest[:4], "little"), int.from_bytes(digest[4:], "little")


def _check_time_ns(now_ns: Any) -> int:
    if isinstance(now_ns, bool) or not isinstance(now_ns, (int, np.integer)):
        raise ValueError(f"time in nanoseconds must be an integer, got {now_ns!r}")
    return int(now_ns)


def _seconds_to_ns(now_s: Any) -> int:
    if isinstance(now_s, bool) or not isinstance(now_s, (int, float, np.integer, np.floating)):
        raise ValueError(f"time in seconds must be a number, got {now_s!r}")
    x = float(now_s)
    if not math.isfinite(x):
        raise ValueError(f"time in seconds must be finite, got {now_s!r}")
    return int(round(x * 1e9))


class LinkImpairment(Generic[T]):
    """The impairment of one link: a seeded scheduler of opaque items, driven by the caller's time.

    ``submit(item, now)`` decides the item's fate and schedules 0, 1 or 2 copies; ``due(now)``
    returns the copies whose release time has come. Times are seconds (``submit``, ``due``) or
    integer nanoseconds (``submit_ns``, ``due_ns``) on any clock, as long as it never goes
    backwards across the calls (checked). O(log n) per copy (a binary heap), no threads, not
    thread-safe: call it from the one thread that sends on the link.
    """

    def __init__(self, spec: ImpairmentSpec, seed: int, link_name: str) -> None:
        if not isinstance(spec, ImpairmentSpec):
            raise ValueError(f"spec must be an ImpairmentSpec, got {spec!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        if not isinstance(link_name, str) or not link_name:
            raise ValueError(f"link_name must be a non-empty string, got {link_name!r}")
        self.spec, self.seed, self.link_name = spec, int(seed), link_name
        self.submitted = 0
        self.dropped = 0            # lost, never scheduled
        self.duplicated = 0         # messages that got a second copy
        self.reordered = 0          # copies held back by reorder_delay_s
        self.released = 0           # copies returned by due()
        self.out_of_order = 0       # released copies that a copy scheduled after them had overtaken
        self.passthrough = spec.is_identity
        self._now_ns = _NEVER
        self._seq = 0
        self._max_released_seq = -1
        self._last_release_ns = _NEVER
        self._heap: list[tuple[int, int, T]] = []
        self._fifo: list[T] = []    # passthrough: released at their submit time, all <= now
        self._fifo_first_ns = _NEVER
        self._delay_ns = int(round(spec.delay_s * 1e9))
        self._hold_ns = int(round(spec.reorder_delay_s * 1e9))
        self._ge = spec.gilbert_elliott
        self._bad = False           # Gilbert-Elliott state; starts good, as netem's does
        self._rng = np.random.Generator(np.random.PCG64(
            np.random.SeedSequence(self.seed, spawn_key=_link_spawn_key(link_name))))
        self._row = _BLOCK
        self._cols: list[list] = []

    def __repr__(self) -> str:
        return (f"LinkImpairment({self.link_name!r}, seed={self.seed}, {self.spec.describe()}; "
                f"pending={self.pending()})")

    # --- the per-message random rows --------------------------------------------------------------
    def _draw_block(self) -> None:
        u = self._rng.random((_BLOCK, _ROW))
        spec = self.spec
        delays = []
        for col in (_U_JIT1, _U_JIT2):
            total_s = np.maximum(0.0, spec.delay_s + spec.jitter.from_uniform(u[:, col]))
            delays.append(np.rint(total_s * 1e9).astype(np.int64).tolist())
        self._cols = [u[:, _U_STATE].tolist(), u[:, _U_LOSS].tolist(), u[:, _U_DUP].tolist(),
                      delays[0], u[:, _U_REO1].tolist(), delays[1], u[:, _U_REO2].tolist()]
        self._row = 0

    def _advance(self, now_ns: int) -> None:
        if now_ns < self._now_ns:
            raise ValueError(f"link {self.link_name}: time went backwards ({now_ns} ns after {self._now_ns} ns); "
                             "submit() and due() must be given times from one clock that never goes back")
        self._now_ns = now_ns

    def _schedule(self, item: T, release_ns: int, held: bool) -> None:
        if held:
            release_ns += self._hold_ns
            self.reordered += 1
        if self.spec.preserve_order:
            if release_ns < self._last_release_ns:
                release_ns = self._last_release_ns
            self._last_release_ns = release_ns
        heapq.heappush(self._heap, (release_ns, self._seq, item))
        self._seq += 1

    # --- the interface ------------------------------------------------------------------------------
    def submit_ns(self, item: T, now_ns: int) -> int:
        """Offer ``item`` to the link at ``now_ns``; returns the copies scheduled: 0 (lost), 1 or 2."""
        now_ns = _check_time_ns(now_ns)
        self._advance(now_ns)
        self.submitted += 1
        if self.passthrough:
            if not self._fifo:
                self._fifo_first_ns = now_ns
            self._fifo.append(item)
            return 1
        if not self.spec.is_random:
            self._schedule(item, now_ns + self._delay_ns, False)
            return 1
        if self._row == _BLOCK:
            self._draw_block()
        i = self._row
        self._row += 1
        u_state, u_loss, u_dup, d1, u_r1, d2, u_r2 = (c[i] for c in self._cols)
        ge = self._ge
        if ge is not None:
            if self._bad:
                if u_state < ge.p_bad_to_good:
                    self._bad = False
            elif u_state < ge.p_good_to_bad:
                self._bad = True
            lost = u_loss < (ge.loss_in_bad if self._bad else ge.loss_in_good)
        else:
            lost = u_loss < self.spec.loss_prob
        if lost:
            self.dropped += 1
            return 0
        p_reorder = self.spec.reorder_prob
        self._schedule(item, now_ns + d1, u_r1 < p_reorder)
        if u_dup < self.spec.duplicate_prob:
            self.duplicated += 1
            self._schedule(item, now_ns + d2, u_r2 < p_reorder)
            return 2
        return 1

    def submit(self, item: T, now_s: float) -> int:
        """:meth:`submit_ns` with the time in seconds (rounded to the nearest nanosecond)."""
        return self.submit_ns(item, _seconds_to_ns(now_s))

    def due_ns(self, now_ns: int) -> list[T]:
        """Remove and return every copy whose release time is <= ``now_ns``, in release order."""
        now_ns = _check_time_ns(now_ns)
        self._advance(now_ns)
        if self.passthrough:
            out, self._fifo = self._fifo, []
            self.released += len(out)
            return out
        heap, out = self._heap, []
        while heap and heap[0][0] <= now_ns:
            _release, seq, item = heapq.heappop(heap)
            if seq < self._max_released_seq:
                self.out_of_order += 1
            else:
                self._max_released_seq = seq
            out.append(item)
        self.released += len(out)
        return out

    def due(self, now_s: float) -> list[T]:
        """:meth:`due_ns` with the time in seconds (rounded to the nearest nanosecond)."""
        return self.due_ns(_seconds_to_ns(now_s))

    def pending(self) -> int:
        """Copies scheduled and not yet released (in flight on the link)."""
        return len(self._fifo) if self.passthrough else len(self._heap)

    def next_release_ns(self) -> int | None:
        """Release time of the earliest pending copy, or None when nothing is pending."""
        if self.passthrough:
            return self._fifo_first_ns if self._fifo else None
        return self._heap[0][0] if self._heap else None

    def next_release_s(self) -> float | None:
        ns = self.next_release_ns()
        return None if ns is None else ns / 1e9

    def stats(self) -> dict[str, int]:
        """Counters for the run's report."""
        return {"submitted": self.submitted, "dropped": self.dropped, "duplicated": self.duplicated,
                "reordered": self.reordered, "released": self.released, "out_of_order": self.out_of_order,
                "pending": self.pending()}


class ImpairedSender(Generic[T]):
    """A link's sending side: items go through the impairment, and ``transmit`` puts them on the wire.

    ``transmit(item, wire_ns)`` is called once per released copy, with the time of the ``send`` or
    ``pump`` call that released it; it is where the link end writes the frame and counts it as
    sent, so that the sent counts (and with them the lockstep expectations) are what the wire
    carried. Call :meth:`pump` once per frame even when nothing new is sent, so that held
    messages leave on time.
    """

    def __init__(self, impairment: LinkImpairment[T], transmit: Callable[[T, int], None]) -> None:
        self.impairment = impairment
        self._transmit = transmit

    def send(self, item: T, t_ns: int) -> int:
        """Submit ``item`` at ``t_ns`` and transmit everything due by then; returns the copies scheduled."""
        copies = self.impairment.submit_ns(item, t_ns)
        self.pump(t_ns)
        return copies

    def pump(self, t_ns: int) -> int:
        """Transmit every copy due by ``t_ns``; returns how many were transmitted."""
        out = self.impairment.due_ns(t_ns)
        for item in out:
            self._transmit(item, t_ns)
        return len(out)
