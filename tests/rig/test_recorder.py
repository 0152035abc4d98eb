"""The recorder's file side: MCAP channels with JSON schemas, candump log, bad batches dropped."""
import json

import can
from mcap.reader import make_reader

from runtime.control_plane import encode_json, encode_records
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


def _file_order(path):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def _tick_batch(source: str, k: int) -> bytes:
    return encode_records([(f"/telemetry/{source}", k * 10_000_000, json.dumps({"k": k}).encode())], tick=k)


def test_lockstep_batches_are_written_tick_by_tick_whatever_order_they_arrive_in(tmp_path):
    """The processes' batches come in no fixed order across processes (the ticks go on the lockstep
    barrier, the batches on Zenoh): the file is the same for any arrival order."""
    names = ("world", "ecu", "plant")
    orders = {
        "in_order": [(n, k) for k in range(6) for n in names],
        "plant_ahead": [("plant", 0), ("plant", 1), ("world", 0), ("ecu", 0), ("plant", 2), ("ecu", 1),
                        ("world", 1), ("world", 2), ("ecu", 2), ("plant", 3), ("ecu", 3), ("world", 3),
                        ("world", 4), ("plant", 4), ("ecu", 4), ("ecu", 5), ("plant", 5), ("world", 5)],
    }
    files = {}
    for label, order in orders.items():
        (tmp_path / label).mkdir()
        rec = McapRecorder(tmp_path / label, lockstep_processes=names)
        for source, k in order:
            rec.add_batch(source, _tick_batch(source, k))
        rec.close()
        assert rec.batches_merged_early == 0 and rec.records_in == rec.records_written == 18
        files[label] = _file_order(tmp_path / label / "run.mcap")
    assert files["in_order"] == files["plant_ahead"]
    assert files["in_order"] == [(f"/telemetry/{n}", k * 10_000_000) for k in range(6) for n in names]


def test_a_batch_of_several_ticks_merges_as_its_ticks_one_by_one(tmp_path):
    """A process puts its records once per RECORD_BATCH_FRAMES frames, each tick led by its marker:
    the file is the one that batches of one tick each make, and a real-time batch (no marker)
    in the same run is written as it comes."""
    from runtime.process_loop import RECORD_BATCH_FRAMES
    names = ("world", "ecu", "plant")
    ticks = 3 * RECORD_BATCH_FRAMES + 4   # a last, short batch as at the end of a run
    files = {}
    for label, size in (("one_tick", 1), ("batched", RECORD_BATCH_FRAMES)):
        (tmp_path / label).mkdir()
        rec = McapRecorder(tmp_path / label, lockstep_processes=names)
        for k0 in range(0, ticks, size):
            for n in names[::-1]:   # another order than the merge rank
                rec.add_batch(n, b"".join(_tick_batch(n, k) for k in range(k0, min(k0 + size, ticks))))
        rec.close()
        assert rec.batches_merged_early == 0 and rec.records_in == rec.records_written == 3 * ticks
        assert rec.per_source == {n: ticks for n in names}
        files[label] = _file_order(tmp_path / label / "run.mcap")
    assert files["batched"] == files["one_tick"] == [(f"/telemetry/{n}", k * 10_000_000)
                                                     for k in range(ticks) for n in names]


def test_split_ticks_keeps_each_ticks_records_and_an_untagged_head():
    from runtime.control_plane import decode_records, split_ticks
    batch = (encode_records([("/a", 1, b"x")]) + encode_records([("/b", 2, b"y"), ("/c", 3, b"z")], tick=7)
             + encode_records([("/d", 4, b"w")], tick=8))
    assert split_ticks(list(decode_records(batch))) == [
        (None, [("/a", 1, b"x")]), (7, [("/b", 2, b"y"), ("/c", 3, b"z")]), (8, [("/d", 4, b"w")])]


def test_a_quiet_process_holds_the_merge_back_only_for_its_window(tmp_path):
    rec = McapRecorder(tmp_path, lockstep_processes=("world", "ecu"))
    window = McapRecorder.MERGE_WINDOW_TICKS
    for k in range(window + 10):   # the ECU never sends a batch
        rec.add_batch("world", _tick_batch("world", k))
    assert rec.records_written == 9 and rec.batches_merged_early == 9
    rec.add_batch("ecu", b"")      # an untagged batch (real time): written at once, merges nothing
    rec.close()                    # the rest, in tick order
    assert rec.records_written == window + 10
    assert [t for _, t in _file_order(tmp_path / "run.mcap")] == [k * 10_000_000 for k in range(window + 10)]


def test_a_can_record_in_any_json_spelling_reaches_candump_and_an_unreadable_one_is_counted(tmp_path):
    """The rig's own compact records take the fast path, any other spelling of the same record the
    JSON parse; the candump lines are the same. One without a frame id or data is counted (and is
    still in run.mcap), never a crash."""
    codec = VehicleCanCodec()
    rec = McapRecorder(tmp_path, can_channel="vcan0")
    msg = codec.encode("SteeringCommand", {"SteerAngleCmd": 0.02, "CmdValid": 1, "SafetyFilterActive": 0})
    form = codec.recorded_form(codec.decode(msg))
    spellings = [encode_json(form), json.dumps(form).encode(), json.dumps(form, indent=2).encode(),
                 json.dumps({k: form[k] for k in reversed(list(form))}).encode()]
    bad = [b"not json", b"[1, 2]", json.dumps({"frame_id": 257}).encode(),
           json.dumps({"frame_id": 257, "data_hex": "xyz"}).encode(),
           json.dumps({"frame_id": -1, "data_hex": "00"}).encode(),
           b'{"frame_id":999999999,"data_hex":"00"}']
    rec.add_batch("ecu", encode_records([("/can/SteeringCommand", k * 10_000_000, d)
                                         for k, d in enumerate(spellings + bad)]))
    rec.close()
    assert rec.candump_unreadable == len(bad) and rec.report()["candump_unreadable"] == len(bad)
    assert rec.per_topic["/can/SteeringCommand"] == len(spellings) + len(bad)
    lines = (tmp_path / "can.log").read_text().splitlines()
    assert len(lines) == len(spellings)
    assert {line.split(" ", 1)[1] for line in lines} == {f"vcan0 101#{bytes(msg.data).hex().upper()} R"}
    assert [bytes(m.data) for m in can.CanutilsLogReader(tmp_path / "can.log")] == [bytes(msg.data)] * len(spellings)
