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
"""
from __future__ import annotations

import hashlib
import heapq
import math
from dataclasses import dataclass
from typing import Any, Callable, Generic, Iterable, Mapping, TypeVar

import numpy as np
from scipy.special import ndtri

__all__ = [
    "DEFAULT_REORDER_DELAY_S", "GilbertElliott", "ImpairedSender", "ImpairmentSpec", "JITTER_KINDS",
    "Jitter", "LINK_MESSAGES", "LINKS", "LinkImpairment", "build_link_impairments",
    "impairments_from_dict", "impairments_to_dict", "link_name", "parse_impairment_options",
]

T = TypeVar("T")

# "<sender>-<receiver>" -> (sending process, receiving process). The CLI validates names here.
LINKS: dict[str, tuple[str, str]] = {
    "ecu-plant": ("ecu", "plant"),     # actuation CAN
    "plant-ecu": ("plant", "ecu"),     # vehicle state CAN
    "ecu-world": ("ecu", "world"),     # ego state UDP
    "world-ecu": ("world", "ecu"),     # object list UDP
    "gnss-ecu": ("gnss", "ecu"),       # NMEA epochs UDP (VVE: the receiver, or the plant's emulated one)
    "gnss-world": ("gnss", "world"),
}
# What each link carries (DBC message names and datagram names), for help texts and reports.
LINK_MESSAGES: dict[str, tuple[str, ...]] = {
    "ecu-plant": ("SteeringCommand", "LongitudinalCommand"),
    "plant-ecu": ("VehicleDynamics", "VehicleMotion", "WheelSpeeds", "VehiclePosition", "VehicleHeading"),
    "ecu-world": ("EgoState",),
    "world-ecu": ("ObjectList",),
    "gnss-ecu": ("GnssToEcu",),
    "gnss-world": ("GnssToWorld",),
}

DEFAULT_REORDER_DELAY_S = 0.02   # two 100 Hz frames: the next message of a 100 Hz stream overtakes
MAX_DELAY_S = 86_400.0           # any delay or jitter parameter beyond a day is a typo, not a test
JITTER_KINDS = ("none", "uniform", "normal", "exponential")
_JITTER_ARITY = {"none": 0, "uniform": 2, "normal": 1, "exponential": 1}
_JITTER_USAGE = {"none": "none", "uniform": "uniform:LOW_S,HIGH_S", "normal": "normal:STD_S",
                 "exponential": "exponential:MEAN_S"}

_BLOCK = 1024                    # messages' worth of uniforms drawn at once
# Columns of the per-message row of uniforms. Fixed, so that message n always sees row n.
_U_STATE, _U_LOSS, _U_DUP, _U_JIT1, _U_REO1, _U_JIT2, _U_REO2 = range(7)
_ROW = 7
_NEVER = -(2 ** 63)


def link_name(sender: str, receiver: str) -> str:
    """The link from process ``sender`` to process ``receiver``; ValueError if the rig has no such link."""
    name = f"{sender}-{receiver}"
    if name not in LINKS:
        raise ValueError(f"no link from {sender!r} to {receiver!r}; the links are {', '.join(LINKS)}")
    return name


def _number(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo):
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ValueError(f"{name} must be a finite number in {interval}, got {value!r}")
    return x


def _probability(name: str, value: Any) -> float:
    return _number(name, value, 0.0, 1.0)


def _parse_floats(text: str, what: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    try:
        return tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{what}: {text!r} is not a comma-separated list of numbers") from None


@dataclass(frozen=True)
class Jitter:
    """The random part J of a copy's delay ``max(0, delay_s + J)``, in seconds.

    ``none``: J = 0. ``uniform:LOW,HIGH``: J uniform on [LOW, HIGH) (LOW may be negative: delay
    0.3 with uniform:-0.01,0.01 is 0.3 s +- 10 ms). ``normal:STD``: J ~ N(0, STD^2).
    ``exponential:MEAN``: J exponential with mean MEAN (only ever adds delay, with a long tail).
    """

    kind: str = "none"
    params: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in _JITTER_ARITY:
            raise ValueError(f"jitter kind must be one of {', '.join(JITTER_KINDS)}, got {self.kind!r}")
        params = tuple(self.params)
        if len(params) != _JITTER_ARITY[self.kind]:
            raise ValueError(f"jitter {self.kind} takes {_JITTER_ARITY[self.kind]} parameter(s) "
                             f"({_JITTER_USAGE[self.kind]}), got {len(params)}: {params!r}")
        if self.kind == "uniform":
            lo = _number("jitter uniform LOW_S", params[0], -MAX_DELAY_S, MAX_DELAY_S)
            hi = _number("jitter uniform HIGH_S", params[1], -MAX_DELAY_S, MAX_DELAY_S)
            if not lo < hi:
                raise ValueError(f"jitter uniform needs LOW_S < HIGH_S, got {lo!r}, {hi!r}")
            params = (lo, hi)
        elif self.kind == "normal":
            params = (_number("jitter normal STD_S", params[0], 0.0, MAX_DELAY_S, lo_open=True),)
        elif self.kind == "exponential":
            params = (_number("jitter exponential MEAN_S", params[0], 0.0, MAX_DELAY_S, lo_open=True),)
        object.__setattr__(self, "params", params)

    @classmethod
    def parse(cls, text: str) -> "Jitter":
        """``none``, ``uniform:LOW_S,HIGH_S``, ``normal:STD_S`` or ``exponential:MEAN_S``."""
        kind, sep, rest = text.strip().partition(":")
        kind = kind.strip().lower()
        if kind not in _JITTER_ARITY:
            raise ValueError(f"unknown jitter distribution {kind!r}; use one of "
                             f"{', '.join(_JITTER_USAGE.values())}")
        if kind == "none":
            if sep and rest.strip():
                raise ValueError(f"jitter none takes no parameters, got {text!r}")
            return cls()
        if not sep or not rest.strip():
            raise ValueError(f"jitter {kind} needs parameters: {_JITTER_USAGE[kind]}")
        return cls(kind, _parse_floats(rest, f"jitter {kind}"))

    def __str__(self) -> str:
        if self.kind == "none":
            return "none"
        return f"{self.kind}:{','.join(repr(p) for p in self.params)}"

    @property
    def mean_s(self) -> float:
        """Mean of J (before the clip at zero total delay)."""
        if self.kind == "uniform":
            return 0.5 * (self.params[0] + self.params[1])
        if self.kind == "exponential":
            return self.params[0]
        return 0.0

    @property
    def std_s(self) -> float:
        """Standard deviation of J (before the clip at zero total delay)."""
        if self.kind == "uniform":
            return (self.params[1] - self.params[0]) / math.sqrt(12.0)
        if self.kind in ("normal", "exponential"):
            return self.params[0]
        return 0.0

    @property
    def min_s(self) -> float:
        """Smallest value J takes (-inf for the normal distribution)."""
        if self.kind == "uniform":
            return self.params[0]
        return -math.inf if self.kind == "normal" else 0.0

    def from_uniform(self, u: np.ndarray) -> np.ndarray:
        """J by inversion of its CDF at ``u`` in [0, 1): one uniform per draw, whatever the kind."""
        if self.kind == "uniform":
            lo, hi = self.params
            return lo + (hi - lo) * u
        if self.kind == "normal":
            return self.params[0] * ndtri(u)        # u == 0 gives -inf, clipped to zero delay later
        if self.kind == "exponential":
            return -self.params[0] * np.log1p(-u)
        return np.zeros_like(u)


@dataclass(frozen=True)
class GilbertElliott:
    """Bursty loss: a good/bad Markov chain stepped once per message, each state with its loss probability.

    With p = ``p_good_to_bad``, r = ``p_bad_to_good``, k = ``loss_in_good``, h = ``loss_in_bad``:
    the chain is in the bad state a fraction pi_B = p / (p + r) of the messages (pi_G = 1 - pi_B),
    stays there 1 / r messages on average, and the mean loss is ``pi_G k + pi_B h``. The mean
    length of a burst (a maximal run of consecutive lost messages) is
    ``mean_loss / P(a message is lost and the next one is not)``, where
    ``P = pi_G k ((1-p)(1-k) + p(1-h)) + pi_B h (r(1-k) + (1-r)(1-h))``; for the pure Gilbert
    model (k = 0, h = 1) this is 1 / r.
    """

    p_good_to_bad: float
    p_bad_to_good: float
    loss_in_good: float = 0.0
    loss_in_bad: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_good_to_bad", _probability("p_good_to_bad", self.p_good_to_bad))
        object.__setattr__(self, "p_bad_to_good", _number("p_bad_to_good", self.p_bad_to_good, 0.0, 1.0,
                                                          lo_open=True))
        object.__setattr__(self, "loss_in_good", _probability("loss_in_good", self.loss_in_good))
        object.__setattr__(self, "loss_in_bad", _probability("loss_in_bad", self.loss_in_bad))

    @classmethod
    def parse(cls, text: str) -> "GilbertElliott":
        """``ge:P_GOOD_TO_BAD,P_BAD_TO_GOOD[,LOSS_IN_GOOD,LOSS_IN_BAD]`` (two values: k = 0, h = 1)."""
        kind, sep, rest = text.strip().partition(":")
        if kind.strip().lower() != "ge" or not sep:
            raise ValueError(f"Gilbert-Elliott loss is written ge:P_GOOD_TO_BAD,P_BAD_TO_GOOD"
                             f"[,LOSS_IN_GOOD,LOSS_IN_BAD], got {text!r}")
        values = _parse_floats(rest, "Gilbert-Elliott loss")
        if len(values) not in (2, 4):
            raise ValueError(f"Gilbert-Elliott loss takes 2 or 4 values (P_GOOD_TO_BAD,P_BAD_TO_GOOD"
                             f"[,LOSS_IN_GOOD,LOSS_IN_BAD]), got {len(values)}: {text!r}")
        return cls(*values)

    def __str__(self) -> str:
        return "ge:" + ",".join(repr(v) for v in (self.p_good_to_bad, self.p_bad_to_good,
                                                  self.loss_in_good, self.loss_in_bad))

    @property
    def stationary_bad(self) -> float:
        """pi_B, the long-run fraction of messages sent in the bad state."""
        return self.p_good_to_bad / (self.p_good_to_bad + self.p_bad_to_good)

    @property
    def mean_loss(self) -> float:
        pb = self.stationary_bad
        return (1.0 - pb) * self.loss_in_good + pb * self.loss_in_bad

    @property
    def mean_bad_sojourn(self) -> float:
        """Mean number of consecutive messages sent in the bad state, 1 / r."""
        return 1.0 / self.p_bad_to_good

    @property
    def mean_burst_length(self) -> float:
        """Mean number of consecutive lost messages (0 without loss, inf if every message is lost)."""
        p, r, k, h = self.p_good_to_bad, self.p_bad_to_good, self.loss_in_good, self.loss_in_bad
        pb = self.stationary_bad
        lost_then_kept = ((1.0 - pb) * k * ((1.0 - p) * (1.0 - k) + p * (1.0 - h))
                          + pb * h * (r * (1.0 - k) + (1.0 - r) * (1.0 - h)))
        loss = self.mean_loss
        if loss == 0.0:
            return 0.0
        return loss / lost_then_kept if lost_then_kept > 0.0 else math.inf

    def to_dict(self) -> dict[str, float]:
        return {"p_good_to_bad": self.p_good_to_bad, "p_bad_to_good": self.p_bad_to_good,
                "loss_in_good": self.loss_in_good, "loss_in_bad": self.loss_in_bad}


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
        set_(self, "delay_s", _number("delay_s", self.delay_s, 0.0, MAX_DELAY_S))
        if isinstance(self.jitter, str):
            set_(self, "jitter", Jitter.parse(self.jitter))
        elif not isinstance(self.jitter, Jitter):
            raise ValueError(f"jitter must be a Jitter or its text form, got {self.jitter!r}")
        if isinstance(self.gilbert_elliott, str):
            set_(self, "gilbert_elliott", GilbertElliott.parse(self.gilbert_elliott))
        elif self.gilbert_elliott is not None and not isinstance(self.gilbert_elliott, GilbertElliott):
            raise ValueError(f"gilbert_elliott must be a GilbertElliott, its text form or None, "
                             f"got {self.gilbert_elliott!r}")
        set_(self, "loss_prob", _probability("loss_prob", self.loss_prob))
        set_(self, "duplicate_prob", _probability("duplicate_prob", self.duplicate_prob))
        set_(self, "reorder_prob", _probability("reorder_prob", self.reorder_prob))
        set_(self, "reorder_delay_s", _number("reorder_delay_s", self.reorder_delay_s, 0.0, MAX_DELAY_S))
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


def impairments_to_dict(specs: Mapping[str, ImpairmentSpec]) -> dict[str, dict[str, Any]]:
    """``{link: spec.to_dict()}`` for ``config.json``."""
    return {link: spec.to_dict() for link, spec in specs.items()}


def impairments_from_dict(d: Mapping[str, Any]) -> dict[str, ImpairmentSpec]:
    """Inverse of :func:`impairments_to_dict`; link names are checked against :data:`LINKS`."""
    out = {}
    for link, spec in d.items():
        if link not in LINKS:
            raise ValueError(f"impairment of unknown link {link!r}; the links are {', '.join(LINKS)}")
        try:
            out[link] = ImpairmentSpec.from_dict(spec)
        except ValueError as exc:
            raise ValueError(f"impairment of link {link}: {exc}") from exc
    return out


def _split_option(option: str, text: str) -> tuple[str, str]:
    link, sep, value = str(text).partition("=")
    link, value = link.strip(), value.strip()
    if not sep or not value:
        raise ValueError(f"{option} {text!r}: expected LINK=VALUE, e.g. {option} ecu-plant=...; "
                         f"the links are {', '.join(LINKS)}")
    if link not in LINKS:
        raise ValueError(f"{option} {text!r}: unknown link {link!r}; the links are {', '.join(LINKS)}")
    return link, value


def _option_number(option: str, text: str, value: str) -> float:
    try:
        return float(value)
    except ValueError:
        raise ValueError(f"{option} {text!r}: {value!r} is not a number") from None


def parse_impairment_options(delay: Iterable[str] | None = (), jitter: Iterable[str] | None = (),
                             loss: Iterable[str] | None = (), duplicate: Iterable[str] | None = (),
                             reorder: Iterable[str] | None = (),
                             preserve_order: Iterable[str] | None = ()) -> dict[str, ImpairmentSpec]:
    """Specs per link from command-line values; a link that no option names is absent (identity).

    ============================  ==============================================================
    ``--delay LINK=S``            fixed delay in seconds (``ecu-plant=0.3``)
    ``--jitter LINK=DIST``        ``none``, ``uniform:LOW_S,HIGH_S``, ``normal:STD_S``, ``exponential:MEAN_S``
    ``--loss LINK=P``             Bernoulli loss probability (``ecu-plant=0.05``)
    ``--loss LINK=ge:P,R[,K,H]``  Gilbert-Elliott: good->bad, bad->good, loss in good, loss in bad
    ``--duplicate LINK=P``        duplication probability
    ``--reorder LINK=P[,HOLD_S]`` reordering probability and hold-back (default 0.02 s)
    ``--preserve-order LINK``     jitter may not reorder this link
    ============================  ==============================================================

    Each argument is the list an ``argparse`` ``action="append"`` option collects (None = not
    given). Every error is a ValueError that names the option and the value given.
    """
    fields: dict[str, dict[str, Any]] = {}
    given: dict[str, list[str]] = {}

    def put(option: str, text: str, link: str, **kw: Any) -> None:
        try:
            ImpairmentSpec(**kw)       # each value is checked on its own first, to name its option
        except ValueError as exc:
            raise ValueError(f"{option} {text!r}: {exc}") from exc
        if any(o.split(" ", 1)[0] == option for o in given.get(link, [])):
            raise ValueError(f"{option} {text!r}: {option} for link {link} is given twice")
        fields.setdefault(link, {}).update(kw)
        given.setdefault(link, []).append(f"{option} {text}")

    for text in delay or ():
        link, value = _split_option("--delay", text)
        put("--delay", text, link, delay_s=_option_number("--delay", text, value))
    for text in jitter or ():
        link, value = _split_option("--jitter", text)
        try:
            j = Jitter.parse(value)
        except ValueError as exc:
            raise ValueError(f"--jitter {text!r}: {exc}") from exc
        put("--jitter", text, link, jitter=j)
    for text in loss or ():
        link, value = _split_option("--loss", text)
        if value.lower().startswith("ge"):
            try:
                ge = GilbertElliott.parse(value)
            except ValueError as exc:
                raise ValueError(f"--loss {text!r}: {exc}") from exc
            put("--loss", text, link, gilbert_elliott=ge)
        else:
            put("--loss", text, link, loss_prob=_option_number("--loss", text, value))
    for text in duplicate or ():
        link, value = _split_option("--duplicate", text)
        put("--duplicate", text, link, duplicate_prob=_option_number("--duplicate", text, value))
    for text in reorder or ():
        link, value = _split_option("--reorder", text)
        prob_text, sep, hold_text = value.partition(",")
        kw: dict[str, Any] = {"reorder_prob": _option_number("--reorder", text, prob_text.strip())}
        if sep:
            kw["reorder_delay_s"] = _option_number("--reorder", text, hold_text.strip())
        put("--reorder", text, link, **kw)
    for text in preserve_order or ():
        link = str(text).strip()
        if link not in LINKS:
            raise ValueError(f"--preserve-order {text!r}: unknown link {link!r}; the links are {', '.join(LINKS)}")
        put("--preserve-order", text, link, preserve_order=True)

    specs = {}
    for link, kw in fields.items():
        try:
            specs[link] = ImpairmentSpec(**kw)
        except ValueError as exc:
            raise ValueError(f"{' / '.join(given[link])}: {exc}") from exc
    return specs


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


def build_link_impairments(specs: Mapping[str, ImpairmentSpec], seed: int,
                           sender: str) -> dict[str, LinkImpairment]:
    """One :class:`LinkImpairment` per link that process ``sender`` sends on (identity where unspecified)."""
    unknown = sorted(set(specs) - set(LINKS))
    if unknown:
        raise ValueError(f"impairment of unknown link(s) {', '.join(unknown)}; the links are {', '.join(LINKS)}")
    mine = [link for link, (src, _dst) in LINKS.items() if src == sender]
    if not mine:
        senders = sorted({src for src, _dst in LINKS.values()})
        raise ValueError(f"process {sender!r} sends on no link; the senders are {', '.join(senders)}")
    return {link: LinkImpairment(specs.get(link, ImpairmentSpec()), seed, link) for link in mine}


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
