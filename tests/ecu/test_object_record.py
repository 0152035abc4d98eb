"""One object record: the wire's ObjectRecord (transport.udp_codec), which the world's sensor
reports, and the ECU's TrackedObject, which is that record plus its time of validity."""
from __future__ import annotations

import dataclasses

from ecu.interfaces import TrackedObject
from transport import udp_codec as u
from virtual_env.geometry import Footprint
from virtual_env.sensor import VirtualSensor


def _names(cls):
    return [f.name for f in dataclasses.fields(cls)]


def test_tracked_object_is_the_record_plus_its_time():
    record = _names(u.ObjectRecord)
    assert record == list(u.ObjectRecord.UNITS)  # the recorded form and schema name every field
    assert _names(TrackedObject) == record[:2] + ["t_s"] + record[2:]


def test_sensor_record_crosses_the_wire_into_a_tracked_object():
    ego = Footprint(0.0, 0.0, 0.0, 4.5, 1.8)
    (rec,) = VirtualSensor().detect(ego, [(42, "bicyclist", Footprint(20.0, 3.0, 1.25, 1.75, 0.5), 1.5, -2.0)])
    assert isinstance(rec, u.ObjectRecord)
    (part,) = u.ObjectList.split(9, [rec])
    header, msg = u.decode(u.encode(part, 3, 2_500_000_000))
    (back,) = msg.objects
    assert back == rec  # every value here is exact in f32
    obj = TrackedObject.from_record(back, header.sender_time_ns / 1e9)
    assert obj == TrackedObject(42, "bicyclist", 2.5, 20.0, 3.0, 1.25, 1.5, -2.0, 1.75, 0.5)
