"""What the recorder dropped reaches the run's problems (and so its verdict), never only a counter."""
from types import SimpleNamespace

from rig.summary.verdict import rig_problems


def _problems(recorder: dict) -> list[str]:
    sup = SimpleNamespace(error=None, procs={"recorder": object()}, run_dir=None)
    return rig_problems(sup, {"recorder": recorder}, recorder)[0]


def test_a_clean_recording_is_no_problem():
    assert _problems({"missing": {}, "bad_batches": 0, "candump_unreadable": 0}) == []


def test_dropped_batches_and_unreadable_can_records_are_problems():
    problems = _problems({"missing": {}, "bad_batches": 2, "candump_unreadable": 3})
    assert problems == ["the recorder dropped 2 malformed record batches",
                        "3 CAN records without a readable frame id and data: in run.mcap, not in can.log"]
