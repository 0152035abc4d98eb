"""A process's end of each link: encode, send, count and record; receive, check, count, keep latest.

:class:`LinkEnd` is what every link end shares: what the process loop calls (``poll``/``drain``,
``end_of_frame``, ``pump``, arrival ``counts`` per message), the impairment of what it sends,
``repeat`` copies per cycle, counting and recording what went on the wire, and the E2E states
and freshness of what it receives. The CAN end talks to any python-can bus through the DBC
codec; the UDP end to a :class:`~transport.udp_link.UdpEndpoint` through the datagram codec; the
GNSS ends (``transport.gnss_link``) carry NMEA. Each counts what it receives, what was bad
(dropped) and what was not theirs, so the summary can say per link what was sent, received and
dropped.
"""
from __future__ import annotations

import logging
from collections import Counter
from typing import Callable

import can

from transport import udp_codec
from transport.can_bus import frame_batch_sender, open_can_bus
from transport.impairment import ImpairmentSpec, LinkImpairment
from transport.impairment_options import LINK_MESSAGES, LINKS
from transport.can_codec import FrameError, VehicleCanCodec
from transport.e2e_check import E2EChecker, E2EState
from transport.udp_link import UdpEndpoint

log = logging.getLogger(__name__)

Recorder = Callable[[str, int, "dict | bytes"], None]   # topic, time, the record (or its JSON, encoded)
Impairments = dict[str, LinkImpairment]  # link name ("ecu-plant", ...) -> its impairment
MESSAGE_LINK = {m: link for link, msgs in LINK_MESSAGES.items() for m in msgs}
CAN_MAX_COUNTER_JUMP = 3     # up to two lost frames in a row still count as OK (with lost frames)
UDP_MAX_SEQUENCE_JUMP = 3


def _check_repeat(repeat: int) -> int:
    """``repeat`` (the run's ``--rate-scale``): how many times each periodic message is sent per
    cycle. The copies go back to back at the cycle's tick, each a new frame (next alive counter
    or sequence number, fresh CRC), so receivers and the recorder carry ``repeat`` times the load."""
    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise ValueError(f"repeat (rate scale) must be a whole number >= 1, got {repeat!r}")
    return repeat


def build_impairments(specs: dict[str, dict], sender: str, seed: int) -> Impairments:
    """The impairments of the links ``sender`` sends on, from the run's ``options["impairment"]``."""
    out: Impairments = {}
    for link, spec in specs.items():
        if LINKS[link][0] == sender:
            imp_spec = ImpairmentSpec.from_dict(spec)
            if not imp_spec.is_identity:
                out[link] = LinkImpairment(imp_spec, seed, link)
    return out


def _own(imps: Impairments | None, sends: set[str]) -> Impairments:
    """The impairments of the links that carry what this link end sends."""
    return {link: imp for link, imp in (imps or {}).items() if sends & set(LINK_MESSAGES[link])}


def impairment_stats(imps: Impairments) -> dict:
    return {link: {"spec": imp.spec.describe(), "submitted": imp.submitted, "dropped": imp.dropped,
                   "duplicated": imp.duplicated, "reordered": imp.reordered, "released": imp.released,
                   "out_of_order": imp.out_of_order, "pending_at_end": imp.pending()}
            for link, imp in imps.items()}


class Freshness:
    """How many receive frames ago each message last arrived, against its cycle time.

    ``tick()`` is called once per frame after the inputs are read; it returns the messages for
    which a whole cycle (rounded up to frames) has just passed without a frame: each missed
    cycle is reported once.
    """

    def __init__(self, cycle_s: dict[str, float], frame_s: float = 0.01) -> None:
        self.period = {n: max(1, round(c / frame_s)) for n, c in cycle_s.items()}
        self.age = {n: 0 for n in cycle_s}
        self.seen = {n: False for n in cycle_s}
        self._fresh: set[str] = set()

    def arrived(self, name: str) -> None:
        self._fresh.add(name)

    def tick(self) -> list[str]:
        missed = []
        for n in self.age:
            if n in self._fresh:
                self.age[n], self.seen[n] = 0, True
            elif self.seen[n]:
                self.age[n] += 1
                if self.age[n] % self.period[n] == 0:
                    missed.append(n)
        self._fresh.clear()
        return missed

    def stale(self, name: str, periods: int) -> bool:
        """Seen before, and nothing for more than ``periods`` cycles."""
        return self.seen[name] and self.age[name] > periods * self.period[name]


class LinkEnd:
    """The core every link end shares (see the module docstring).

    A subclass sets ``consumes`` (the messages it receives) and calls :meth:`_init_receiving`,
    implements ``poll(timeout)`` (at most one message) and ``_transmit(item, t_ns)`` (one item on
    the wire), and names its E2E record topic in ``_e2e_topic(name)``.
    """

    counts: dict[str, int]                 # messages arrived, valid or not
    impairments: Impairments = {}
    _now_ns = 0

    def _init_receiving(self, consumes, cycle_s: dict[str, float], modulo: int, max_delta: int) -> None:
        self.consumes = set(consumes)
        self.counts = {n: 0 for n in consumes}
        self.valid = {n: 0 for n in consumes}
        self.errors: Counter = Counter()
        self.e2e = {n: E2EChecker(n, modulo=modulo, max_delta=max_delta) for n in consumes}
        self.freshness = Freshness(cycle_s)

    def poll(self, timeout: float) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def drain(self) -> None:
        while self.poll(0.0):
            pass

    def _transmit(self, item, t_ns: int) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _submit(self, link: str, item, t_ns: int) -> None:
        """Send ``item`` now, or hand it to ``link``'s impairment, which releases it in ``pump``."""
        imp = self.impairments.get(link)
        if imp is None:
            self._transmit(item, t_ns)
        else:
            imp.submit(item, t_ns / 1e9)
            self.pump(t_ns)

    def pump(self, t_ns: int) -> None:
        """Put on the wire whatever the impairment releases by ``t_ns`` (called every frame)."""
        for imp in self.impairments.values():
            for item in imp.due(t_ns / 1e9):
                self._transmit(item, t_ns)

    def _e2e_topic(self, name: str) -> tuple[str, str]:  # pragma: no cover - interface
        """(record topic, receiving node) of ``name``'s E2E state changes."""
        raise NotImplementedError

    def _e2e_event(self, name: str, state: E2EState, old: E2EState | None) -> None:
        if old is not None:
            topic, node = self._e2e_topic(name)
            self._record(topic, self._now_ns, {"node": node, "message": name, "from": old.value, "to": state.value})

    def end_of_frame(self, t_ns: int) -> None:
        """After the frame's inputs are in: age every message; a period without one is NO_NEW_DATA."""
        self._now_ns = t_ns
        for name in self.freshness.tick():
            self._e2e_event(name, *self.e2e[name].no_new_data())

    def stats(self) -> dict:
        return {"received": dict(self.valid), "dropped": dict(self.errors),
                "impairment": impairment_stats(self.impairments),
                "e2e": {n: c.summary() for n, c in self.e2e.items()}}


class CanLinkEnd(LinkEnd):
    """One node (``"ECU"`` or ``"PLANT"`` in the DBC) on the vehicle CAN."""

    _now_ns = 0

    def __init__(self, bus: can.BusABC, codec: VehicleCanCodec, node: str, sent: dict[str, int],
                 record: Recorder, impairments: Impairments | None = None, repeat: int = 1,
                 hold_until_pump: bool = False) -> None:
        self.bus, self.codec, self.node = bus, codec, node
        # hold_until_pump: the frames sent in a frame period go on the bus together at its pump()
        # (transport.can_bus.frame_batch_sender), in the order sent; the process loop pumps right
        # after step(), before it acknowledges the tick
        self._held: list[can.Message] | None = [] if hold_until_pump else None
        self._send_together = frame_batch_sender(bus) if hold_until_pump else None
        self.repeat = _check_repeat(repeat)
        self.sends = set(codec.messages_sent_by(node))
        self.impairments = _own(impairments, self.sends)
        consumes = codec.messages_received_by(node)
        self._init_receiving(consumes, {n: codec.cycle_time_s(n) for n in consumes},
                             modulo=16, max_delta=CAN_MAX_COUNTER_JUMP)
        self.latest: dict[str, dict] = {}                   # name -> decoded physical signals
        self.latest_counter: dict[str, int] = {}
        self.foreign = 0
        self._sent, self._record = sent, record
        self._id_to_name = {codec.frame_id(n): n for n in self.consumes}
        self.saturated: Counter = Counter()   # frames sent with a signal clamped to its DBC range
        self.unsendable: Counter = Counter()  # frames not sent: a non-finite signal

    @classmethod
    def open(cls, can_cfg, node: str, sent: dict[str, int], record: Recorder,
             impairments: Impairments | None = None, repeat: int = 1) -> "CanLinkEnd":
        """Open the run's configured bus (a ``runtime.run_config.CanConfig``) and say which it is in the log."""
        bus, desc = open_can_bus(can_cfg.interface, can_cfg.channel, host=can_cfg.host, port=can_cfg.port)
        log.info("CAN: %s", desc)
        return cls(bus, VehicleCanCodec(), node, sent, record, impairments, repeat, hold_until_pump=True)

    def shutdown(self) -> None:
        self._send_held()
        self.bus.shutdown()

    def pump(self, t_ns: int) -> None:
        super().pump(t_ns)
        self._send_held()

    def _send_held(self) -> None:
        if self._held:
            held, self._held = self._held, []
            self._send_together(held)

    def send(self, name: str, signals: dict, t_ns: int) -> None:
        """Encode and send one frame of ``name`` (``repeat`` frames, each with the next alive counter)."""
        if name not in self.sends:
            raise ValueError(f"{self.node} does not send {name}; it sends {sorted(self.sends)}")
        saturated = self.saturated[name]
        msg = self._send_one(name, signals, t_ns)
        saturated = self.saturated[name] > saturated
        for _ in range(self.repeat - 1):
            if msg is None:   # not sendable: each copy is counted as not sent
                self._send_one(name, signals, t_ns)
                continue
            # a copy: the same signals with the next counter, without encoding them again
            msg = self.codec.next_copy(msg)
            self.saturated[name] += saturated
            self._submit(MESSAGE_LINK[name], (name, msg), t_ns)

    def _send_one(self, name: str, signals: dict, t_ns: int) -> can.Message | None:
        """Encode and send one frame; the frame sent, or None if it could not be."""
        try:
            msg = self.codec.encode(name, signals)
        except ValueError as exc:
            # A physical value outside the DBC range (a wheel spinning up off the road, say) is sent
            # saturated, as a real ECU's signal would be, and counted; never a crash.
            try:
                msg = self.codec.encode(name, signals, clamp=True)
            except ValueError as exc2:
                # non-finite: nothing honest can be sent; the receiver's watchdog sees the gap
                self.unsendable[name] += 1
                if self.unsendable[name] <= 3:
                    log.error("%s not sent: %s", name, exc2)
                return None
            self.saturated[name] += 1
            if self.saturated[name] <= 3:
                log.warning("%s sent saturated to its DBC range: %s", name, exc)
        self._submit(MESSAGE_LINK[name], (name, msg), t_ns)
        return msg

    def _transmit(self, item: tuple[str, can.Message], t_ns: int) -> None:
        name, msg = item
        msg.timestamp = t_ns / 1e9
        if self._held is not None:
            self._held.append(msg)
        else:
            self.bus.send(msg)
        self._sent[name] = self._sent.get(name, 0) + 1
        # the frame as its receiver decodes it, straight to its JSON where the codec can
        form = self.codec.recorded_json(msg)
        if form is None:
            form = self.codec.recorded_form(self.codec.decode(msg))
        self._record(f"/can/{name}", t_ns, form)

    def poll(self, timeout: float) -> bool:
        msg = self.bus.recv(timeout)
        if msg is None:
            return False
        name = self._id_to_name.get(msg.arbitration_id)
        if name is None or msg.is_error_frame or msg.is_remote_frame:
            self.foreign += 1
            return True
        self.counts[name] += 1
        try:
            frame = self.codec.decode(msg)
        except FrameError as exc:
            self.errors[name] += 1
            if self.errors[name] <= 3:
                log.warning("dropped a bad %s frame: %s", name, exc)
            self._e2e_event(name, *self.e2e[name].error())
            return True
        state, old = self.e2e[name].frame(frame.alive_counter)
        self._e2e_event(name, state, old)
        self.valid[name] += 1
        self.freshness.arrived(name)
        if state is not E2EState.REPEATED:  # a repeated counter carries nothing new
            self.latest[name] = frame.signals
            self.latest_counter[name] = frame.alive_counter
        return True

    def _e2e_topic(self, name: str) -> tuple[str, str]:
        return f"/e2e/can/{self.node.lower()}", self.node

    def stats(self) -> dict:
        return {**super().stats(), "foreign": self.foreign, "saturated": dict(self.saturated),
                "unsendable": dict(self.unsendable)}


class UdpLinkEnd(LinkEnd):
    """One process's UDP socket: sends one datagram type, receives another."""

    def __init__(self, endpoint: UdpEndpoint, sends: list[str], receives: list[str], sent: dict[str, int],
                 record: Recorder, impairments: Impairments | None = None, repeat: int = 1) -> None:
        self.endpoint = endpoint
        self.repeat = _check_repeat(repeat)
        self.sends = set(sends)
        self.impairments = _own(impairments, self.sends)
        self._init_receiving(receives, {n: 1.0 / udp_codec.DATAGRAMS_BY_NAME[n].RATE_HZ for n in receives},
                             modulo=2 ** 32, max_delta=UDP_MAX_SEQUENCE_JUMP)
        self.latest: dict[str, tuple[udp_codec.Header, object]] = {}
        self._seq: Counter = Counter()
        self._sent, self._record = sent, record
        self.on_message: Callable[[udp_codec.Header, object], None] | None = None

    def send(self, msg, t_ns: int, valid: bool = True) -> None:
        """Send ``msg`` (``repeat`` datagrams, each with the next sequence number)."""
        if msg.NAME not in self.sends:
            raise ValueError(f"this link sends {sorted(self.sends)}, not {msg.NAME}")
        for _ in range(self.repeat):
            self._send_one(msg, t_ns, valid)

    def _send_one(self, msg, t_ns: int, valid: bool) -> None:
        seq = self._seq[msg.NAME]
        self._seq[msg.NAME] += 1
        item = (msg, udp_codec.encode(msg, seq, t_ns, valid),
                {"sequence": seq, "sender_time_ns": t_ns, "valid": valid, **msg.recorded_form()})
        self._submit(MESSAGE_LINK[msg.NAME], item, t_ns)

    def _transmit(self, item: tuple, t_ns: int) -> None:
        msg, datagram, recorded = item
        self.endpoint.send(datagram)
        self._sent[msg.NAME] = self._sent.get(msg.NAME, 0) + 1
        self._record(f"/udp/{msg.NAME}", t_ns, recorded)

    def poll(self, timeout: float) -> bool:
        data = self.endpoint.recv(timeout)
        if data is None:
            return False
        try:
            header, msg = udp_codec.decode(data)
        except udp_codec.DatagramError as exc:
            self.errors["malformed"] += 1
            if self.errors["malformed"] <= 3:
                log.warning("dropped a bad datagram: %s", exc)
            return True
        name = msg.NAME
        if name not in self.consumes:
            self.errors[f"unexpected_{name}"] += 1
            return True
        self.counts[name] += 1
        self.valid[name] += 1
        state, old = self.e2e[name].frame(header.sequence)
        self._e2e_event(name, state, old)
        self.freshness.arrived(name)
        if state is E2EState.REPEATED:
            return True
        self.latest[name] = (header, msg)
        if self.on_message is not None:
            self.on_message(header, msg)
        return True

    def _e2e_topic(self, name: str) -> tuple[str, str]:
        receiver = udp_codec.DATAGRAMS_BY_NAME[name].RECEIVER
        return f"/e2e/udp/{receiver}", receiver

    def stats(self) -> dict:
        return {**super().stats(), "foreign": self.endpoint.stats.foreign_dropped}
