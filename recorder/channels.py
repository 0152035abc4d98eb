"""MCAP channels: every recorded topic and its JSON Schema, derived from the wire definitions.

``/can/<Message>`` comes from the DBC, ``/udp/<Datagram>`` from transport.udp_codec; the rest are
the processes' telemetry and events. The ``/foxglove/*`` channels the recorder adds beside these
carry Foxglove's own protobuf schemas (``recorder.foxglove``), not JSON.
"""
from __future__ import annotations

from functools import lru_cache

from transport import udp_codec

TELEMETRY = {"type": "object", "description": "per-tick telemetry of one process; numbers in SI units named in the keys",
             "additionalProperties": {"type": ["number", "boolean", "string", "null"]}}
EVENTS = {"type": "object", "properties": {"source": {"type": "string"}, "event": {"type": "string"},
                                           "detail": {"type": "object"}}}
E2E = {"type": "object", "description": "a receiver's E2E state change for one message",
       "properties": {"node": {"type": "string"}, "message": {"type": "string"},
                      "from": {"type": "string"}, "to": {"type": "string"}}}
ACTORS = {"type": "object", "properties": {"actors": {"type": "array", "items": {"type": "object", "properties": {
    "actor_id": {"type": "integer"}, "kind": {"type": "string"}, "x_m": {"type": "number"},
    "y_m": {"type": "number"}, "yaw_rad": {"type": "number"}, "speed_mps": {"type": "number"},
    "length_m": {"type": "number"}, "width_m": {"type": "number"}, "active": {"type": "boolean"}}}}}}


@lru_cache(maxsize=None)
def _codec():
    from transport.can_codec import VehicleCanCodec
    return VehicleCanCodec()


def schema_for(topic: str) -> tuple[str, dict]:
    """(schema name, JSON Schema) of a topic."""
    if topic.startswith("/can/"):
        name = topic[5:]
        return f"vve_rig.can.{name}", _codec().json_schema(name)
    if topic.startswith("/udp/"):
        name = topic[5:]
        return f"vve_rig.udp.{name}", udp_codec.json_schema(name)
    if topic == "/events":
        return "vve_rig.Event", EVENTS
    if topic.startswith("/e2e/"):
        return "vve_rig.E2ETransition", E2E
    if topic == "/world/actors":
        return "vve_rig.Actors", ACTORS
    return "vve_rig.Telemetry", TELEMETRY
