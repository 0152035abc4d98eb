"""The recorder's file side: MCAP channels with JSON schemas, candump log, bad batches dropped."""
import json

import can
from mcap.reader import make_reader

from runtime.control_plane import encode_records
from recorder.main import McapRecorder
from transport.can_codec import VehicleCanCodec


def test_records_go_to_mcap_channels_and_can_frames_to_candump(tmp_path):
    codec = VehicleCanCodec()
    rec = McapRecorder(tmp_path, can_channel="vcan0")
    frames = []
    for k in range(5):
        msg = codec.encode("SteeringCommand", {"SteerAngleCmd": 0.01 * k, "CmdValid": 1, "SafetyFilterActive": 0})
        frames.append(msg)
        batch = encode_records([
            ("/can/SteeringCommand", k * 10_000_000, json.dumps(codec.recorded_form(codec.decode(msg))).encode()),
            ("/telemetry/ecu", k * 10_000_000, json.dumps({"speed_mps": 10.0 + k}).encode()),
        ])
        rec.add_batch("ecu", batch)
    rec.add_batch("ecu", b"\x05\x00garbage")
    rec.close()
    rec.close()  # safe twice
    assert rec.bad_batches == 1 and rec.per_source["ecu"] == 10

    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/can/SteeringCommand", "/telemetry/ecu"}
        schema = summary.schemas[topics["/can/SteeringCommand"].schema_id]
        assert schema.encoding == "jsonschema" and b"SteerAngleCmd" in schema.data
        msgs = [(c.topic, m.log_time, json.loads(m.data)) for _, c, m in reader.iter_messages()]
    steer = [d for t, _, d in msgs if t == "/can/SteeringCommand"]
    assert [round(d["signals"]["SteerAngleCmd"], 4) for d in steer] == [0.0, 0.01, 0.02, 0.03, 0.04]
    assert [lt for t, lt, _ in msgs if t == "/telemetry/ecu"] == [k * 10_000_000 for k in range(5)]

    logged = list(can.CanutilsLogReader(tmp_path / "can.log"))
    assert [bytes(m.data) for m in logged] == [bytes(m.data) for m in frames]
    assert all(m.arbitration_id == 0x101 for m in logged)
