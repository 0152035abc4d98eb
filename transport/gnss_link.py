"""The GNSS link: NMEA 0183 epochs over UDP, one epoch per datagram, as an RTK receiver streams them.

The sender (the GNSS replayer, or in the closed-loop variant the plant's emulated receiver) sends
each epoch to every destination it is configured for (the ECU, and the world), as receivers with an
Ethernet port stream one NMEA output to several UDP destinations. A destination's message name is
``GnssTo<Dest>`` (``GnssToEcu``, ``GnssToWorld``), so that the supervisor's lockstep expectations
and the summary's link table count each destination on its own.

The receiving end checks every sentence (checksum, talker, fields) with
``transport.nmea.parse_epoch_datagram``; a bad datagram is counted by the kind of damage and
dropped, never believed. NMEA has no sequence number, so freshness (NO_NEW_DATA) is all that is
checked beyond the sentence itself.
"""
from __future__ import annotations

import datetime as _dt
import logging
from collections import Counter
from dataclasses import dataclass
from typing import Callable

from transport import nmea
from transport.gnss_fix import GnssFix
from transport.impairment import LinkImpairment
from transport.links import Freshness, LinkEnd, build_impairments, impairment_stats
from transport.udp_link import UdpEndpoint

log = logging.getLogger(__name__)

Recorder = Callable[[str, int, dict], None]


def message_name(dest: str) -> str:
    """The counted name of the GNSS stream to ``dest`` ("ecu" -> "GnssToEcu")."""
    return "GnssTo" + dest.capitalize()


GNSS_MESSAGES = {dest: message_name(dest) for dest in ("ecu", "world")}


def is_gnss_message(name: str) -> bool:
    """A GNSS stream's counted name, to a rig process or not (``GnssToMirror``: --gnss-mirror)."""
    return name.startswith("GnssTo")


def fix_key(fix: GnssFix) -> str:
    """An epoch's name across processes: its UTC time of day in whole milliseconds."""
    return str(int(round(fix.t_s * 1000.0)) % 86_400_000)


def fix_record(fix: GnssFix) -> dict:
    """The decoded form of an epoch for the recorder (the payload text is recorded beside it)."""
    return {"t_s": fix.t_s, "lat_deg": fix.lat_deg, "lon_deg": fix.lon_deg, "height_m": fix.height_m,
            "quality": fix.quality.name, "speed_mps": fix.speed_mps, "course_deg": fix.course_deg,
            "heading_deg": fix.heading_deg}


class GnssSender(LinkEnd):
    """Sends each epoch as one datagram to every destination (``dest -> UdpEndpoint``)."""

    def __init__(self, endpoints: dict[str, UdpEndpoint], sent: dict[str, int], record: Recorder,
                 impairments: dict[str, LinkImpairment] | None = None, talker: str = "GN",
                 start_date: tuple[int, int, int] | None = None) -> None:
        self.endpoints, self._sent, self._record, self.talker = endpoints, sent, record, talker
        # RMC needs a date (gpsd takes no time from GGA without one): the fix's own, else the
        # run's start date, moved on a day each time the time of day wraps past midnight
        self._start_date = None if start_date is None else _dt.date(*start_date)
        self._days, self._last_tod = 0, None
        self.impairments = {dest: imp for dest, imp in (impairments or {}).items() if dest in endpoints}
        for dest in endpoints:
            sent.setdefault(message_name(dest), 0)

    def date_of(self, fix: GnssFix) -> tuple[int, int, int] | None:
        """The UTC date the epoch's RMC carries (see ``__init__``)."""
        if self._last_tod is not None and fix.t_s < self._last_tod - 43_200.0:
            self._days += 1
        self._last_tod = fix.t_s
        if fix.utc_date is not None or self._start_date is None:
            return fix.utc_date
        d = self._start_date + _dt.timedelta(days=self._days)
        return d.year, d.month, d.day

    def send(self, fix: GnssFix, t_ns: int) -> None:
        payload = nmea.epoch_datagram(fix, talker=self.talker, date=self.date_of(fix))
        for dest in self.endpoints:
            self._submit(dest, (dest, payload, fix), t_ns)
        self.pump(t_ns)

    def _transmit(self, item: tuple[str, bytes, GnssFix], t_ns: int) -> None:
        dest, payload, fix = item
        self.endpoints[dest].send(payload)
        name = message_name(dest)
        self._sent[name] += 1
        self._record(f"/gnss/{dest}", t_ns, {"nmea": payload.decode("ascii"), **fix_record(fix)})

    def stats(self) -> dict:
        return {"impairment": impairment_stats({f"gnss-{d}": imp for d, imp in self.impairments.items()})}

    def shutdown(self) -> None:
        for ep in self.endpoints.values():
            ep.shutdown()


@dataclass(frozen=True)
class ReceivedFix:
    fix: GnssFix
    arrival_t_s: float  # the receiving process's frame time when it arrived


class GnssLinkEnd(LinkEnd):
    """A process's GNSS input: parses, counts and keeps the latest fix (and every new one)."""

    def __init__(self, endpoint: UdpEndpoint, dest: str, rate_hz: float) -> None:
        self.endpoint = endpoint
        self.name = message_name(dest)
        self.consumes = {self.name}
        self.counts = {self.name: 0}
        self.valid = {self.name: 0}
        self.errors: Counter = Counter()
        self.latest: ReceivedFix | None = None
        self.new_fixes: list[ReceivedFix] = []  # arrived since the caller last cleared it
        self._now_s = 0.0
        self.freshness = Freshness({self.name: 1.0 / rate_hz})

    def poll(self, timeout: float) -> bool:
        data = self.endpoint.recv(timeout)
        if data is None:
            return False
        self.counts[self.name] += 1
        try:
            fix = nmea.parse_epoch_datagram(data)
        except nmea.NmeaError as exc:
            self.errors[self.name] += 1
            self.errors[f"nmea_{exc.kind}"] += 1
            if self.errors[self.name] <= 3:
                log.warning("dropped a bad NMEA datagram: %s", exc)
            return True
        self.valid[self.name] += 1
        self.freshness.arrived(self.name)
        got = ReceivedFix(fix, self._now_s)
        self.latest = got
        self.new_fixes.append(got)
        return True

    def end_of_frame(self, t_ns: int) -> None:
        self._now_s = t_ns / 1e9
        self.freshness.tick()

    def stale(self, periods: int) -> bool:
        return self.freshness.stale(self.name, periods)

    def stats(self) -> dict:
        return {"received": dict(self.valid),
                "dropped": {self.name: self.errors[self.name]} if self.errors[self.name] else {},
                "damage": {k[5:]: v for k, v in self.errors.items() if k.startswith("nmea_")},
                "foreign": self.endpoint.stats.foreign_dropped}


def open_gnss_sender(cfg, sent: dict, record):
    """The run's GNSS stream out (the replayer's, or the closed-loop plant's): one socket per
    destination (``gnss_<dest>`` to ``<dest>_gnss``), with the ``gnss-<dest>`` impairments."""
    imps = build_impairments(cfg.options.get("impairment", {}), "gnss", cfg.seed)
    endpoints = {dest: UdpEndpoint(cfg.udp_address(f"gnss_{dest}"), cfg.udp_address(f"{dest}_gnss"),
                                   allow_non_loopback=cfg.allow_network)
                 for dest in ("ecu", "world")}
    mirror = cfg.options["vve"].get("mirror")
    if mirror:  # --gnss-mirror: gpsd or a logger listens to the run (counted as GnssToMirror)
        endpoints["mirror"] = UdpEndpoint(("127.0.0.1", 0), (mirror[0], int(mirror[1])))
    return GnssSender(endpoints,
                      sent, record, {link[5:]: imp for link, imp in imps.items()},
                      start_date=tuple(cfg.options["vve"]["utc_date_at_start"]))


def open_gnss_receiver(cfg, dest: str) -> "GnssLinkEnd":
    """``dest``'s ("ecu" or "world") end of the run's GNSS stream."""
    return GnssLinkEnd(UdpEndpoint(cfg.udp_address(f"{dest}_gnss"), cfg.udp_address(f"gnss_{dest}"),
                                   allow_non_loopback=cfg.allow_network), dest,
                       cfg.options["vve"]["rate_hz"])
