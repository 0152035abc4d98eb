"""Open the vehicle CAN bus for a rig process.

``open_can_bus("auto")`` picks SocketCAN (``vcan0`` by default) where the kernel has it and otherwise
the rig's loopback virtual CAN bus (``transport.socketcand_server``, reached through python-can's own
``socketcand`` interface). Any other python-can interface name ("socketcan", "socketcand", "pcan",
"kvaser", "virtual", ...) is passed straight to ``can.Bus``, so a real adapter is a matter of
configuration. Every backend returns a plain python-can ``BusABC``.

python-can's ``udp_multicast`` interface is refused by default: it never chooses an outgoing
interface, so without a multicast route on ``lo`` its frames leave through the machine's real network,
and nothing in this rig may send traffic anywhere but loopback.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Callable

import can

__all__ = ["ARPHRD_CAN", "DEFAULT_CHANNEL", "frame_batch_sender", "open_can_bus", "socketcand_send_command",
           "vcan_available"]

DEFAULT_CHANNEL = "vcan0"
ARPHRD_CAN = 280  # link type of CAN network devices in /sys/class/net/<dev>/type
_SYS_CLASS_NET = "/sys/class/net"


def vcan_available(channel: str = DEFAULT_CHANNEL) -> bool:
    """True if the kernel has a SocketCAN network device named ``channel`` (vcan or real CAN)."""
    if not channel or "/" in channel or channel in (".", ".."):
        return False
    try:
        with open(os.path.join(_SYS_CLASS_NET, channel, "type"), encoding="ascii") as handle:
            return int(handle.read().strip()) == ARPHRD_CAN
    except (OSError, ValueError):
        return False


_HEX_BYTE = tuple(f"{x:x}" for x in range(256))


def socketcand_send_command(msg: can.Message) -> str:
    """The ``< send ... >`` command python-can's socketcand client writes for ``msg``
    (``convert_can_message_to_ascii_message``), character for character, at a third of its cost:
    the byte texts come from a table."""
    can_id = msg.arbitration_id
    id_text = f"{can_id & 0x1FFFFFFF:08X}" if msg.is_extended_id else f"{can_id & 0x7FF:03X}"
    length = msg.dlc
    return f"< send {id_text} {length:X} {' '.join([_HEX_BYTE[x] for x in msg.data[:length]])} >"


def frame_batch_sender(bus: can.BusABC) -> Callable[[list[can.Message]], None]:
    """How to put several frames on ``bus`` at once, in order. python-can's socketcand client: all
    of them in one TCP write (the protocol is a stream of ``< send ... >`` commands, so the server,
    the rig's or a real socketcand, reads them as if written one by one; one write wakes it once
    for a node's whole cycle instead of once per frame). Any other bus: frame by frame."""
    from can.interfaces.socketcand.socketcand import SocketCanDaemonBus
    tcp_send = getattr(bus, "_tcp_send", None)
    if isinstance(bus, SocketCanDaemonBus) and callable(tcp_send):
        def send_together(msgs: list[can.Message]) -> None:
            tcp_send("".join([socketcand_send_command(m) for m in msgs]))
        return send_together

    def send_each(msgs: list[can.Message]) -> None:
        for m in msgs:
            bus.send(m)
    return send_each


class _PartialReadFilter(logging.Filter):
    """python-can's socketcand client reads the TCP stream 1024 bytes at a time and logs a warning
    each time a read ends inside a frame, which it then completes from the next read: a stream's
    normal state, and at --rate-scale 10 (a cycle's 50 frames in one write) thousands of lines a
    run. Its other warnings (bad data, discarded input) pass."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Got incomplete message")


def _socketcand(channel: str, host: str, port: int | None, why: str,
                kwargs: dict[str, Any]) -> tuple[can.BusABC, str]:
    if port is None:
        raise ValueError(
            f"{why}the rig's loopback virtual CAN bus needs its TCP port: start "
            "`python -m transport.socketcand_server --port P` (the supervisor does) and pass port=P")
    kwargs.setdefault("tcp_tune", True)
    client_log = logging.getLogger("can.interfaces.socketcand.socketcand")
    if not any(isinstance(f, _PartialReadFilter) for f in client_log.filters):
        client_log.addFilter(_PartialReadFilter())
    bus = can.Bus(interface="socketcand", channel=channel, host=host, port=port, **kwargs)
    return bus, f"socketcand protocol on {host}:{port}, channel {channel}"


def open_can_bus(interface: str = "auto", channel: str | None = None, host: str = "127.0.0.1",
                 port: int | None = None, *, allow_udp_multicast: bool = False,
                 **kwargs: Any) -> tuple[can.BusABC, str]:
    """Open a python-can bus for the vehicle CAN; return it with a one-line description for the log.

    interface:
        "auto": SocketCAN ``channel`` (default vcan0) if the kernel has it, else the rig's loopback
        virtual CAN bus at ``host:port`` (ValueError if ``port`` is missing).
        "socketcand": python-can's socketcand client at ``host:port`` (``tcp_tune`` defaults to True).
        Anything else ("socketcan", "pcan", "virtual", ...): ``can.Bus(interface=..., channel=...,
        **kwargs)``.
    allow_udp_multicast:
        ``udp_multicast`` is refused unless this is true (it may send frames off the machine).
    kwargs:
        passed to ``can.Bus`` (e.g. ``can_filters``, ``bitrate``, ``receive_own_messages``).
    """
    if not isinstance(interface, str) or not interface:
        raise ValueError(f"interface must be a python-can interface name or 'auto', got {interface!r}")
    name = interface.strip().lower()
    if name == "udp_multicast" and not allow_udp_multicast:
        raise ValueError(
            "refusing python-can's udp_multicast interface: it never chooses an outgoing interface, so "
            "without a route for its multicast group on lo its frames leave through the machine's real "
            "network, and the rig must keep all traffic on loopback. Use interface='auto' (SocketCAN "
            "vcan0 or the rig's loopback virtual CAN bus); pass allow_udp_multicast=True only inside a "
            "network namespace that the rig set up itself")
    if name == "auto":
        chan = channel or DEFAULT_CHANNEL
        if vcan_available(chan):
            bus = can.Bus(interface="socketcan", channel=chan, **kwargs)
            return bus, f"SocketCAN {chan}"
        why = f"SocketCAN {chan} not found in this kernel; "
        bus, where = _socketcand(chan, host, port, why, kwargs)
        return bus, f"{why}using the rig's loopback virtual CAN bus ({where})"
    if name == "socketcand":
        bus, where = _socketcand(channel or DEFAULT_CHANNEL, host, port, "", kwargs)
        return bus, f"python-can socketcand client ({where})"
    if name == "socketcan":
        chan = channel or DEFAULT_CHANNEL
        bus = can.Bus(interface="socketcan", channel=chan, **kwargs)
        return bus, f"SocketCAN {chan}"
    bus = can.Bus(interface=interface, channel=channel, **kwargs)
    note = " (in-process only: other processes cannot see it)" if name == "virtual" else ""
    return bus, f"python-can {interface} interface, channel {channel}{note}"
