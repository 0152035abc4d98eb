"""Which process receives each message of the rig's links: from the DBC, the datagram table and
the GNSS streams (the supervisor's lockstep expectations and the summary's link table)."""
from __future__ import annotations

from functools import lru_cache

from transport import udp_codec
from transport.can_codec import VehicleCanCodec
from transport.gnss_link import GNSS_MESSAGES


@lru_cache(maxsize=None)
def _consumers() -> tuple[tuple[str, str], ...]:
    codec = VehicleCanCodec()
    consumers = {m: "plant" for m in codec.messages_received_by("PLANT")}
    consumers.update({m: "ecu" for m in codec.messages_received_by("ECU")})
    for t in udp_codec.DATAGRAM_TYPES.values():
        consumers[t.NAME] = t.RECEIVER
    consumers.update({name: dest for dest, name in GNSS_MESSAGES.items()})
    return tuple(consumers.items())


def message_consumers() -> dict[str, str]:
    """Message name -> the process that receives it."""
    return dict(_consumers())
