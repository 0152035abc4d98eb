"""Bad input never crashes a decoder: random and bit-flipped CAN frames, datagrams, scenario files.

Each decoder either returns a value or raises its own documented error (FrameError,
DatagramError, ScenarioError), never anything else.
"""
from __future__ import annotations

import os
import tomllib

import can
from hypothesis import HealthCheck, given, settings, strategies as st

from runtime.errors import ScenarioError
from runtime.scenario import SCENARIO_DIR, _Loader
from transport import udp_codec
from transport.can_codec import FrameError, VehicleCanCodec
from transport.links import CanLinkEnd

# RIG_FUZZ_EXAMPLES=20000 python -m pytest tests/faults/test_fuzz_decoders.py  for a deep run
EXAMPLES = int(os.environ.get("RIG_FUZZ_EXAMPLES", "400"))
CODEC = VehicleCanCodec()
IDS = [CODEC.frame_id(n) for n in CODEC.message_names()]


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF)), st.binary(max_size=8),
       st.booleans(), st.booleans())
def test_can_decoder_on_random_frames(frame_id, data, extended, remote):
    msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=extended, is_remote_frame=remote,
                      dlc=len(data))
    try:
        CODEC.decode(msg)
    except FrameError:
        pass


@settings(max_examples=EXAMPLES // 2, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(IDS), st.binary(min_size=0, max_size=8)), max_size=40))
def test_can_link_end_counts_and_drops_garbage_without_crashing(frames):
    """The receiving link end over a real python-can bus (the in-process 'virtual' interface)."""
    channel = "fuzz"
    with can.Bus(interface="virtual", channel=channel) as tx, can.Bus(interface="virtual", channel=channel) as rx:
        end = CanLinkEnd(rx, CODEC, "ECU", {}, lambda *a: None)
        for fid, data in frames:
            tx.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        n = 0
        while end.poll(0.0):
            n += 1
        end.end_of_frame(0)
        assert n == len(frames)
        consumed = [f for f in frames if CODEC.message_name(f[0]) in end.consumes]
        assert sum(end.counts.values()) == len(consumed)
        assert sum(end.valid.values()) + sum(end.errors.values()) == len(consumed)


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.binary(max_size=200))
def test_datagram_decoder_on_random_bytes_with_our_header(tail):
    body = udp_codec.HEADER.pack(udp_codec.MAGIC, 1, 2, 1, 0, 0, len(tail), 0) + tail
    for d in (body, body + udp_codec.CRC.pack(udp_codec.zlib.crc32(body))):
        try:
            udp_codec.decode(d)
        except udp_codec.DatagramError:
            pass


FARS145 = tomllib.loads((SCENARIO_DIR / "fars145.toml").read_text())
leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                 st.text(max_size=8), st.lists(st.floats(-100, 100), max_size=3))


def _mutations(doc):
    """Paths into the fars145 document, so mutations hit real keys as well as random ones."""
    paths = []

    def walk(node, path):
        if isinstance(node, dict):
            for k, v in node.items():
                paths.append(path + [k])
                walk(v, path + [k])
        elif isinstance(node, list):
            for i, v in enumerate(node):
                paths.append(path + [i])
                walk(v, path + [i])
    walk(doc, [])
    return paths


PATHS = _mutations(FARS145)


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(PATHS), leaf), min_size=1, max_size=4))
def test_scenario_loader_on_mutated_files_gives_only_scenario_errors(mutations):
    import copy
    doc = copy.deepcopy(FARS145)
    for path, value in mutations:
        node = doc
        try:
            for p in path[:-1]:
                node = node[p]
            node[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue
    try:
        _Loader("fuzz.toml").load(doc)
    except ScenarioError as exc:
        assert str(exc).startswith("fuzz.toml: ")
