"""The random parts of a link impairment: the jitter distributions and the Gilbert-Elliott loss model.

:class:`Jitter` is the random part of a copy's delay, drawn by inversion of its CDF from one
uniform per draw; :class:`GilbertElliott` is the two-state Markov chain of bursty loss (Bernoulli
loss is a plain probability of :class:`transport.impairment.ImpairmentSpec`). Both are immutable,
checked on construction, and have a text form for the command line. Full description:
``docs/impairment.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["GilbertElliott", "JITTER_KINDS", "Jitter", "MAX_DELAY_S", "check_number", "check_probability",
           "parse_floats"]

MAX_DELAY_S = 86_400.0           # any delay or jitter parameter beyond a day is a typo, not a test
JITTER_KINDS = ("none", "uniform", "normal", "exponential")
_JITTER_ARITY = {"none": 0, "uniform": 2, "normal": 1, "exponential": 1}
_JITTER_USAGE = {"none": "none", "uniform": "uniform:LOW_S,HIGH_S", "normal": "normal:STD_S",
                 "exponential": "exponential:MEAN_S"}


def check_number(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo):
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ValueError(f"{name} must be a finite number in {interval}, got {value!r}")
    return x


def check_probability(name: str, value: Any) -> float:
    return check_number(name, value, 0.0, 1.0)


def parse_floats(text: str, what: str) -> tuple[float, ...]:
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
            lo = check_number("jitter uniform LOW_S", params[0], -MAX_DELAY_S, MAX_DELAY_S)
            hi = check_number("jitter uniform HIGH_S", params[1], -MAX_DELAY_S, MAX_DELAY_S)
            if not lo < hi:
                raise ValueError(f"jitter uniform needs LOW_S < HIGH_S, got {lo!r}, {hi!r}")
            params = (lo, hi)
        elif self.kind == "normal":
            params = (check_number("jitter normal STD_S", params[0], 0.0, MAX_DELAY_S, lo_open=True),)
        elif self.kind == "exponential":
            params = (check_number("jitter exponential MEAN_S", params[0], 0.0, MAX_DELAY_S, lo_open=True),)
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
        return cls(kind, parse_floats(rest, f"jitter {kind}"))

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
            # imported here: scipy.special costs every rig process ~0.25 s of start-up, and only
            # normal jitter needs it
            from scipy.special import ndtri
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
        object.__setattr__(self, "p_good_to_bad", check_probability("p_good_to_bad", self.p_good_to_bad))
        object.__setattr__(self, "p_bad_to_good", check_number("p_bad_to_good", self.p_bad_to_good, 0.0, 1.0,
                                                                      lo_open=True))
        object.__setattr__(self, "loss_in_good", check_probability("loss_in_good", self.loss_in_good))
        object.__setattr__(self, "loss_in_bad", check_probability("loss_in_bad", self.loss_in_bad))

    @classmethod
    def parse(cls, text: str) -> "GilbertElliott":
        """``ge:P_GOOD_TO_BAD,P_BAD_TO_GOOD[,LOSS_IN_GOOD,LOSS_IN_BAD]`` (two values: k = 0, h = 1)."""
        kind, sep, rest = text.strip().partition(":")
        if kind.strip().lower() != "ge" or not sep:
            raise ValueError(f"Gilbert-Elliott loss is written ge:P_GOOD_TO_BAD,P_BAD_TO_GOOD"
                             f"[,LOSS_IN_GOOD,LOSS_IN_BAD], got {text!r}")
        values = parse_floats(rest, "Gilbert-Elliott loss")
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
