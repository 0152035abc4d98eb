"""Live GNSS sources (VVE with a real car): NMEA over UDP, gpsd, and a receiver on a serial port.

``--gnss SOURCE`` names one:

* ``udp://ADDR:PORT[?from=HOST[:PORT]]``: NMEA 0183 datagrams (one sentence or a whole epoch each)
  from a receiver or a bridge. Binding anything but loopback needs ``allow_network`` (the
  command line's ``--gnss-allow-network``) and a ``from`` sender; only that sender (address, or
  address and port) is accepted, anything else is counted as foreign and dropped. On loopback
  without ``from``, any loopback sender is accepted.
* ``gpsd://HOST:PORT``: gpsd's JSON watch stream (TPV, ATT, SKY) through ``gpsdclient``.
* ``serial:///dev/ttyX[?baud=N]``: NMEA lines from a serial port (pyserial; 115200 baud unless
  given).

Each source reads on its own thread, so that a fix is timed (CLOCK_MONOTONIC) the moment its last
part arrives, and hands out :class:`LiveFix` es through ``on_fix`` (called on the reader thread)
or, without one, through a queue (``get``). Damaged input is counted by the kind of damage and
dropped; what the source said that could not be used is in :meth:`LiveGnssSource.stats`.
"""
from __future__ import annotations

import ipaddress
import logging
import queue
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable
from urllib.parse import parse_qs, urlsplit

from transport import gpsd_json, nmea
from transport.gnss_epochs import EpochAssembler, EpochPart
from transport.gnss_fix import GnssFix
from transport.udp_link import is_loopback

log = logging.getLogger(__name__)

DEFAULT_BAUD = 115_200
NMEA_TIMED = (nmea.GGA, nmea.RMC)
MAX_RAW_KEPT = 10_000   # raw parts kept for the recorder between two drains


class SourceError(ValueError):
    """A ``--gnss`` source that cannot be used: a malformed URL, or one that cannot be opened."""


@dataclass(frozen=True)
class SourceSpec:
    url: str
    kind: str                      # "udp" | "gpsd" | "serial"
    host: str = ""
    port: int = 0
    path: str = ""                 # serial device
    baud: int = DEFAULT_BAUD
    sender: tuple[str, int | None] | None = None   # udp: the one sender accepted


def _port(text: str, url: str) -> int:
    if not text.isdigit() or not 0 < int(text) < 65536:
        raise SourceError(f"--gnss {url}: the port must be a number from 1 to 65535, got {text!r}")
    return int(text)


def _host_port(netloc: str, url: str) -> tuple[str, int]:
    host, sep, port = netloc.rpartition(":")
    host = host.strip("[]")
    if not sep or not host:
        raise SourceError(f"--gnss {url}: give HOST:PORT")
    return host, _port(port, url)


def parse_source(url: str, allow_network: bool = False) -> SourceSpec:
    """The source a ``--gnss`` URL names (see the module docstring); :class:`SourceError` says
    what is wrong with it."""
    parts = urlsplit(url)
    query = parse_qs(parts.query, keep_blank_values=True)
    known = {"udp": {"from"}, "gpsd": set(), "serial": {"baud"}}
    if parts.scheme not in known:
        raise SourceError(f"--gnss {url}: the source must be udp://ADDR:PORT, gpsd://HOST:PORT or "
                          "serial:///dev/DEVICE?baud=N")
    unknown = set(query) - known[parts.scheme]
    if unknown:
        raise SourceError(f"--gnss {url}: unknown option(s) {sorted(unknown)} for {parts.scheme}://")
    if parts.scheme == "serial":
        if not parts.path.startswith("/") or parts.netloc:
            raise SourceError(f"--gnss {url}: give the device's absolute path, serial:///dev/ttyUSB0")
        baud = query.get("baud", [str(DEFAULT_BAUD)])[0]
        if not baud.isdigit() or int(baud) <= 0:
            raise SourceError(f"--gnss {url}: baud must be a positive whole number, got {baud!r}")
        return SourceSpec(url, "serial", path=parts.path, baud=int(baud))
    host, port = _host_port(parts.netloc, url)
    if parts.scheme == "gpsd":
        if not allow_network and not is_loopback(host):
            raise SourceError(f"--gnss {url}: gpsd on another host ({host}) needs --gnss-allow-network")
        return SourceSpec(url, "gpsd", host, port)
    sender = None
    if "from" in query:
        text = query["from"][0]
        s_host, sep, s_port = text.rpartition(":") if text.count(":") == 1 else (text, "", "")
        try:
            ipaddress.ip_address(s_host)
        except ValueError:
            raise SourceError(f"--gnss {url}: from= takes the sender's IP address (and :PORT), got {text!r}") from None
        sender = (s_host, _port(s_port, url) if sep else None)
    if not is_loopback(host):
        if not allow_network:
            raise SourceError(f"--gnss {url}: binding {host} lets traffic in from the network; add "
                              "--gnss-allow-network to do so on purpose")
        if sender is None:
            raise SourceError(f"--gnss {url}: on a network address only one sender is accepted; name it "
                              f"with ?from=ADDR[:PORT], e.g. udp://{host}:{port}?from=192.168.1.50")
    return SourceSpec(url, "udp", host, port, sender=sender)


@dataclass(frozen=True)
class LiveFix:
    fix: GnssFix
    arrival_ns: int   # CLOCK_MONOTONIC when the epoch's last part arrived


class LiveGnssSource:
    """A live source read on its own thread (see the module docstring)."""

    def __init__(self, spec: SourceSpec) -> None:
        self.spec = spec
        self.counts: Counter = Counter()    # what arrived and what became of it
        self.on_fix: Callable[[LiveFix], None] | None = None
        self.ended: str | None = None       # why the source stopped, if it did
        self.first_foreign: str | None = None
        self._fixes: queue.SimpleQueue = queue.SimpleQueue()
        self._raw: queue.SimpleQueue = queue.SimpleQueue()   # (arrival_ns, text) for the recorder
        self._raw_kept = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.assembler = EpochAssembler()

    # --- for the user ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"gnss-{self.spec.kind}", daemon=True)
        self._thread.start()

    def get(self, timeout: float) -> LiveFix | None:
        """The next fix (when no ``on_fix`` takes them), or None within ``timeout``."""
        try:
            return self._fixes.get(timeout=timeout)
        except queue.Empty:
            return None

    def raw_parts(self) -> list[tuple[int, str]]:
        """What arrived since the last call, as text, for the recording."""
        out = []
        while True:
            try:
                out.append(self._raw.get_nowait())
            except queue.Empty:
                self._raw_kept = 0
                return out

    def close(self) -> None:
        self._stop.set()
        self._interrupt()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def stats(self) -> dict:
        return {"source": self.spec.url, **dict(self.counts), "late_parts": self.assembler.late_parts,
                "orphan_parts": self.assembler.orphan_parts, "first_foreign_sender": self.first_foreign,
                "ended": self.ended}

    # --- for the kinds ------------------------------------------------------------------------
    def _read(self) -> None:
        raise NotImplementedError

    def _interrupt(self) -> None:
        """Wake the reader thread from a blocking read (close)."""

    def _run(self) -> None:
        try:
            self._read()
        except Exception as exc:  # noqa: BLE001 - the source ends with its reason, the run goes on
            if not self._stop.is_set():
                self.ended = f"{self.spec.url}: {type(exc).__name__}: {exc}"
                log.warning("GNSS source ended: %s", self.ended)
        finally:
            for epoch in self.assembler.flush():
                self._hand_out(epoch)
            if self.ended is None and not self._stop.is_set():
                self.ended = f"{self.spec.url}: the stream closed"

    def _keep_raw(self, arrival_ns: int, text: str) -> None:
        if self._raw_kept < MAX_RAW_KEPT:
            self._raw.put((arrival_ns, text))
            self._raw_kept += 1
        else:
            self.counts["raw_not_recorded"] += 1

    def _add_part(self, part: EpochPart) -> None:
        for epoch in self.assembler.add(part):
            self._hand_out(epoch)

    def _hand_out(self, epoch: list[EpochPart]) -> None:
        fix = self._fix_of(epoch)
        if fix is None:
            self.counts["epochs_without_fix"] += 1
            return
        self.counts["fixes"] += 1
        live = LiveFix(fix, epoch[-1].arrival_ns)
        if self.on_fix is not None:
            self.on_fix(live)
        else:
            self._fixes.put(live)

    def _fix_of(self, epoch: list[EpochPart]) -> GnssFix | None:
        raise NotImplementedError


class _NmeaSource(LiveGnssSource):
    """NMEA 0183 sentences, from datagrams or lines."""

    def _sentences(self, data: bytes, arrival_ns: int) -> None:
        self._keep_raw(arrival_ns, data.decode("ascii", "replace"))
        for line in data.split(b"\n"):
            line = line.strip(b"\r\n\t ")
            if not line:
                continue
            self.counts["sentences"] += 1
            try:
                s = nmea.parse_sentence(line)
            except nmea.NmeaError as exc:
                self.counts[f"nmea_{exc.kind}"] += 1
                if exc.kind != "type" and self.counts["nmea_damaged_logged"] < 3:
                    self.counts["nmea_damaged_logged"] += 1
                    log.warning("GNSS source %s: dropped a sentence: %s", self.spec.url, exc)
                continue
            t = s.time_s if isinstance(s, NMEA_TIMED) else None
            self._add_part(EpochPart(type(s).__name__, t, s, arrival_ns))

    def _fix_of(self, epoch: list[EpochPart]) -> GnssFix | None:
        return nmea.fix_from_sentences([p.value for p in epoch], index=0)


class UdpNmeaSource(_NmeaSource):
    def __init__(self, spec: SourceSpec) -> None:
        super().__init__(spec)
        self._sock = socket.socket(socket.AF_INET6 if ":" in spec.host else socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((spec.host, spec.port))
        except OSError as exc:
            self._sock.close()
            raise SourceError(f"--gnss {spec.url}: cannot listen on UDP {spec.host}:{spec.port}: {exc}") from exc
        self._sock.settimeout(0.2)
        self.counts.update({"datagrams": 0, "foreign": 0})

    def _accepts(self, src: tuple) -> bool:
        if self.spec.sender is None:
            return is_loopback(src[0])
        host, port = self.spec.sender
        return src[0] == host and (port is None or src[1] == port)

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data, src = self._sock.recvfrom(65535)
            except socket.timeout:
                continue
            arrival = time.monotonic_ns()
            self.counts["datagrams"] += 1
            if not self._accepts(src):
                self.counts["foreign"] += 1
                if self.first_foreign is None:
                    self.first_foreign = f"{src[0]}:{src[1]}"
                    log.warning("GNSS source %s: dropped datagrams from %s (not the configured sender)",
                                self.spec.url, self.first_foreign)
                continue
            self._sentences(data, arrival)

    def _interrupt(self) -> None:
        self._sock.close()


class SerialNmeaSource(_NmeaSource):
    def __init__(self, spec: SourceSpec) -> None:
        super().__init__(spec)
        import serial  # pyserial
        try:
            self._port = serial.Serial(spec.path, spec.baud, timeout=0.2)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SourceError(f"--gnss {spec.url}: cannot open the serial port: {exc}") from exc
        self._serial_error = serial.SerialException

    def _read(self) -> None:
        buf = b""
        try:
            while not self._stop.is_set():
                chunk = self._port.read(self._port.in_waiting or 1)
                if not chunk:
                    continue
                arrival = time.monotonic_ns()
                buf += chunk
                if len(buf) > 65536:   # no line end in 64 kB: not NMEA at this baud rate
                    self.counts["overlong_lines"] += 1
                    buf = b""
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    self._sentences(line, arrival)
        finally:
            self._port.close()


class GpsdSource(LiveGnssSource):
    def __init__(self, spec: SourceSpec) -> None:
        super().__init__(spec)
        from gpsdclient import GPSDClient
        self._client = GPSDClient(spec.host, spec.port, timeout=5.0)
        try:   # connect now, so that a gpsd that is not there is an error at set-up
            self._lines = self._client.json_stream()
            self._first = next(self._lines)
        except (OSError, StopIteration) as exc:
            raise SourceError(f"--gnss {spec.url}: cannot read gpsd at {spec.host}:{spec.port}: "
                              f"{exc or 'the connection closed'} (is gpsd running, e.g. "
                              f"`gpsd -N -S {spec.port} udp://127.0.0.1:10110`?)") from exc
        self._client.sock.settimeout(None)
        self._sky: dict | None = None

    def _read(self) -> None:
        self._report(self._first)
        for line in self._lines:
            if self._stop.is_set():
                return
            self._report(line)

    def _report(self, line: str) -> None:
        arrival = time.monotonic_ns()
        self.counts["reports"] += 1
        try:
            r = gpsd_json.parse_report(line)
            kind = r["class"]
            if kind == "SKY":
                self._sky = r
            if kind not in ("TPV", "ATT"):
                self.counts[f"gpsd_{kind.lower()}"] += 1
                return
            when = gpsd_json.tpv_time(r) if kind == "TPV" else None
        except gpsd_json.GpsdError as exc:
            self.counts[f"gpsd_{exc.kind}"] += 1
            return
        if kind == "TPV" and when is None:   # no fix yet (mode 0-1): nothing to time an epoch by
            self.counts["gpsd_tpv_without_time"] += 1
            return
        self._keep_raw(arrival, line)
        self._add_part(EpochPart(kind, None if when is None else when[0], r, arrival))

    def _fix_of(self, epoch: list[EpochPart]) -> GnssFix | None:
        tpv = next((p.value for p in reversed(epoch) if p.kind == "TPV"), None)
        att = next((p.value for p in reversed(epoch) if p.kind == "ATT"), None)
        if tpv is None:
            return None
        try:
            return gpsd_json.fix_from_reports(tpv, att, self._sky)
        except gpsd_json.GpsdError as exc:
            self.counts[f"gpsd_{exc.kind}"] += 1
            return None

    def _interrupt(self) -> None:
        sock = self._client.sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)   # wakes the reader's blocking read
            except OSError:
                pass


def open_source(spec: SourceSpec) -> LiveGnssSource:
    """The source, opened (bound, connected) but not started: :class:`SourceError` if it cannot be."""
    return {"udp": UdpNmeaSource, "serial": SerialNmeaSource, "gpsd": GpsdSource}[spec.kind](spec)
