"""UDP datagram codec: round trips, every kind of damage is rejected with a reason, fuzzing never crashes."""
import math
import struct
import zlib

import pytest
from hypothesis import given, settings, strategies as st

from transport import udp_codec as u


def _ego():
    return u.EgoState(x_m=123.456789, y_m=-98.7654321, yaw_rad=1.5, speed_mps=9.5, yaw_rate_radps=-0.1,
                      ax_mps2=-3.25, ay_mps2=0.5, steer_angle_rad=0.05, source=0, fix_quality=0)


def _objects(n):
    return [u.ObjectRecord(i, u.OBJECT_CLASSES[i % 4], i * 1.5, -i * 0.5, 0.1 * i, 5.0, -1.0, 1.8, 0.6)
            for i in range(n)]


def test_ego_state_round_trip_keeps_doubles_exact_and_floats_to_f32():
    d = u.encode(_ego(), sequence=41, sender_time_ns=1_234_567_890)
    header, msg = u.decode(d)
    assert header == u.Header(msg_type=1, sequence=41, sender_time_ns=1_234_567_890)
    assert header.valid
    assert (msg.x_m, msg.y_m, msg.yaw_rad) == (123.456789, -98.7654321, 1.5)
    assert msg.ax_mps2 == -3.25 and math.isclose(msg.yaw_rate_radps, -0.1, rel_tol=1e-6)
    assert len(d) == u.HEADER.size + u.EgoState.PAYLOAD.size + u.CRC.size


def test_object_list_round_trip_and_split_into_parts_that_fit_a_datagram():
    objs = _objects(70)
    parts = u.ObjectList.split(7, objs)
    assert [p.parts for p in parts] == [3, 3, 3] and [p.part for p in parts] == [0, 1, 2]
    back = []
    for p in parts:
        d = u.encode(p, 0, 0)
        assert len(d) <= u.MAX_DATAGRAM_BYTES
        _, m = u.decode(d)
        assert m.list_id == 7
        back.extend(m.objects)
    assert [o.object_id for o in back] == list(range(70))
    assert back[3].kind == "vehicle" and back[1].x_m == 1.5


def test_empty_object_list_is_one_datagram():
    (p,) = u.ObjectList.split(1, [])
    _, m = u.decode(u.encode(p, 0, 0))
    assert m.objects == () and m.parts == 1


def test_invalid_flag_is_carried():
    h, _ = u.decode(u.encode(_ego(), 0, 0, valid=False))
    assert not h.valid


@pytest.mark.parametrize("damage, reason", [
    (lambda d: d[:10], "shorter than header"),
    (lambda d: b"XXXX" + d[4:], "bad magic"),
    (lambda d: d[:4] + bytes([9]) + d[5:], "unsupported version"),
    (lambda d: d[:-1] + bytes([d[-1] ^ 0x01]), "CRC mismatch"),
    (lambda d: d[:30] + bytes([d[30] ^ 0x80]) + d[31:], "CRC mismatch"),
    (lambda d: d + b"\0", "payload_length"),
])
def test_damaged_datagrams_are_rejected_with_a_reason(damage, reason):
    with pytest.raises(u.DatagramError, match=reason):
        u.decode(damage(u.encode(_ego(), 3, 4)))


def _reseal(body: bytes) -> bytes:
    return body + u.CRC.pack(zlib.crc32(body))


def test_well_sealed_but_wrong_contents_are_rejected():
    ego = u.encode(_ego(), 0, 0)[:-4]
    wrong_type = ego[:5] + bytes([77]) + ego[6:]
    with pytest.raises(u.DatagramError, match="unknown msg_type"):
        u.decode(_reseal(wrong_type))
    # an object list that claims more objects than it carries
    ol = u.encode(u.ObjectList(1, tuple(_objects(2))), 0, 0)[:-4]
    bad_count = ol[:u.HEADER.size + 4] + struct.pack("<H", 5) + ol[u.HEADER.size + 6:]
    with pytest.raises(u.DatagramError, match="says 5 objects"):
        u.decode(_reseal(bad_count))
    bad_class = bytearray(ol)
    bad_class[u.HEADER.size + 8 + 4] = 200
    with pytest.raises(u.DatagramError, match="class code"):
        u.decode(_reseal(bytes(bad_class)))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_the_decoder(data):
    try:
        u.decode(data)
    except u.DatagramError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=0), st.integers(min_value=0, max_value=7))
def test_any_single_bit_flip_is_caught(pos, bit):
    d = bytearray(u.encode(u.ObjectList(2, tuple(_objects(3))), 9, 10))
    d[pos % len(d)] ^= 1 << bit
    with pytest.raises(u.DatagramError):
        u.decode(bytes(d))


def test_json_schema_covers_every_recorded_field():
    for t in u.DATAGRAM_TYPES.values():
        schema = u.json_schema(t.NAME)
        assert schema["title"] == t.NAME
    rec = _ego().recorded_form()
    assert set(rec) <= set(u.json_schema("EgoState")["properties"])
    with pytest.raises(ValueError, match="unknown datagram"):
        u.json_schema("Nope")


# --- PointCloud (sensor kind lidar) ------------------------------------------------------------------

def _cloud(n, seed=0):
    import numpy as np
    rng = np.random.default_rng(seed)
    return rng.uniform(-120.0, 120.0, (n, 3)), rng.integers(0, 64, n)


def test_point_cloud_round_trip_to_a_centimetre_split_into_datagrams_that_fit():
    import numpy as np
    xyz, ring = _cloud(1000)
    pts = u.PointCloud.points_of(xyz, ring)
    parts = u.PointCloud.split(12, 987_654_321, pts)
    assert len(parts) == math.ceil(1000 / u.PointCloud.MAX_PER_DATAGRAM) and {p.parts for p in parts} == {len(parts)}
    got = []
    for i, p in enumerate(parts):
        d = u.encode(p, i, 5_000_000)
        assert len(d) <= u.MAX_DATAGRAM_BYTES
        header, m = u.decode(d)
        assert (m.scan_id, m.pose_time_ns, m.part) == (12, 987_654_321, i)
        got.append(m.points)
    back = np.concatenate(got)
    assert np.abs(u.PointCloud.xyz_m(back) - xyz).max() <= 0.005 + 1e-6   # rounded to 1 cm
    assert (back["ring"] == ring).all()
    assert u.PointCloud.split(0, 0, pts[:0])[0].parts == 1   # an empty scan is one empty datagram


def test_point_cloud_refuses_points_the_wire_cannot_hold_and_damage_is_named():
    import numpy as np
    with pytest.raises(ValueError, match="327"):
        u.PointCloud.points_of([[400.0, 0.0, 0.0]], [0])
    with pytest.raises(ValueError, match="finite"):
        u.PointCloud.points_of([[math.nan, 0.0, 0.0]], [0])
    good = u.encode(u.PointCloud.split(1, 2, u.PointCloud.points_of(*_cloud(10)))[0], 0, 0)
    head, payload = good[:u.HEADER.size], bytearray(good[u.HEADER.size:-4])
    struct.pack_into("<H", payload, 8, 11)   # says 11 points, holds 10

    def reseal(pl):
        h = bytearray(head)
        struct.pack_into("<H", h, 20, len(pl))
        body = bytes(h) + bytes(pl)
        return body + struct.pack("<I", zlib.crc32(body))
    with pytest.raises(u.DatagramError, match="11 points"):
        u.decode(reseal(payload))
    payload = bytearray(good[u.HEADER.size:-4])
    struct.pack_into("<HH", payload, 4, 3, 3)   # part 3 of 3
    with pytest.raises(u.DatagramError, match="part 3 of 3"):
        u.decode(reseal(payload))
    assert np.isfinite(u.PointCloud.xyz_m(u.decode(good)[1].points)).all()


def test_gather_part_joins_a_whole_in_part_order_and_gives_up_older_incomplete_ones():
    pending = {}
    assert u.gather_part(pending, 5, 1, 3, "5b") == (None, 0)
    assert u.gather_part(pending, 6, 0, 2, "6a") == (None, 0)
    assert u.gather_part(pending, 6, 1, 2, "6b") == (["6a", "6b"], 1)   # 5 is given up, incomplete
    assert pending == {}
    assert u.gather_part(pending, 7, 0, 1, "7") == (["7"], 0)
    # a part that says another part count (a peer's bug) does not crash the join
    assert u.gather_part(pending, 8, 2, 3, "8c") == (None, 0)
    assert u.gather_part(pending, 8, 0, 2, "8a") == (["8a", "8c"], 0)
