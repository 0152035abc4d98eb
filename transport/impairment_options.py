"""The rig's links and their impairment options: the link table, the ``--delay``/``--loss``/...
command-line values, the ``config.json`` form, and one :class:`LinkImpairment` per link a process
sends on. Full description: ``docs/impairment.md``.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

from transport.impairment import ImpairmentSpec, LinkImpairment
from transport.impairment_models import GilbertElliott, Jitter

__all__ = [
    "LINK_MESSAGES", "LINKS", "build_link_impairments", "impairments_from_dict", "impairments_to_dict",
    "link_name", "parse_impairment_options",
]

# "<sender>-<receiver>" -> (sending process, receiving process). The CLI validates names here.
LINKS: dict[str, tuple[str, str]] = {
    "ecu-plant": ("ecu", "plant"),     # actuation CAN
    "plant-ecu": ("plant", "ecu"),     # vehicle state CAN
    "ecu-world": ("ecu", "world"),     # ego state UDP
    "world-ecu": ("world", "ecu"),     # object list or LiDAR point cloud UDP
    "gnss-ecu": ("gnss", "ecu"),       # NMEA epochs UDP (VVE: the receiver, or the plant's emulated one)
    "gnss-world": ("gnss", "world"),
}
# What each link carries (DBC message names and datagram names), for help texts and reports.
LINK_MESSAGES: dict[str, tuple[str, ...]] = {
    "ecu-plant": ("SteeringCommand", "LongitudinalCommand"),
    "plant-ecu": ("VehicleDynamics", "VehicleMotion", "WheelSpeeds", "VehiclePosition", "VehicleHeading"),
    "ecu-world": ("EgoState",),
    "world-ecu": ("ObjectList", "PointCloud"),
    "gnss-ecu": ("GnssToEcu",),
    "gnss-world": ("GnssToWorld",),
}


def link_name(sender: str, receiver: str) -> str:
    """The link from process ``sender`` to process ``receiver``; ValueError if the rig has no such link."""
    name = f"{sender}-{receiver}"
    if name not in LINKS:
        raise ValueError(f"no link from {sender!r} to {receiver!r}; the links are {', '.join(LINKS)}")
    return name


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


def _jitter_fields(text: str, value: str) -> dict[str, Any]:
    """The spec field of one ``--jitter LINK=DIST`` (``text``) with its value ``DIST``."""
    try:
        j = Jitter.parse(value)
    except ValueError as exc:
        raise ValueError(f"--jitter {text!r}: {exc}") from exc
    return {"jitter": j}


def _loss_fields(text: str, value: str) -> dict[str, Any]:
    """The spec field of one ``--loss LINK=P`` or ``--loss LINK=ge:...`` (``text``) with its value."""
    if value.lower().startswith("ge"):
        try:
            ge = GilbertElliott.parse(value)
        except ValueError as exc:
            raise ValueError(f"--loss {text!r}: {exc}") from exc
        return {"gilbert_elliott": ge}
    return {"loss_prob": _option_number("--loss", text, value)}


def _reorder_fields(text: str, value: str) -> dict[str, Any]:
    """The spec fields of one ``--reorder LINK=P[,HOLD_S]`` (``text``) with its value ``P[,HOLD_S]``."""
    prob_text, sep, hold_text = value.partition(",")
    kw: dict[str, Any] = {"reorder_prob": _option_number("--reorder", text, prob_text.strip())}
    if sep:
        kw["reorder_delay_s"] = _option_number("--reorder", text, hold_text.strip())
    return kw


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

    # option -> its values and how one value becomes ImpairmentSpec fields
    options = (
        ("--delay", delay, lambda t, v: {"delay_s": _option_number("--delay", t, v)}),
        ("--jitter", jitter, _jitter_fields),
        ("--loss", loss, _loss_fields),
        ("--duplicate", duplicate, lambda t, v: {"duplicate_prob": _option_number("--duplicate", t, v)}),
        ("--reorder", reorder, _reorder_fields),
    )
    for option, values, to_fields in options:
        for text in values or ():
            link, value = _split_option(option, text)
            put(option, text, link, **to_fields(text, value))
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


