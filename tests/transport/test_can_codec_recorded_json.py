"""A sender's record of a frame it encoded, written straight as JSON, is byte for byte what
encoding the receiver's decoded form gives, over every message and the edges of every range."""
import random

from runtime.control_plane import encode_json
from transport.can_codec import VehicleCanCodec


def test_recorded_json_is_the_encoded_recorded_form_of_the_decoded_frame():
    codec, rnd = VehicleCanCodec(), random.Random(20261225)
    checked = 0
    for name in codec.message_names():
        limits = codec._spec(name).limits
        for i in range(400):
            signals = {}
            for sig, (lo, hi) in limits.items():
                pick = rnd.random()
                signals[sig] = lo if pick < 0.1 else hi if pick < 0.2 else 0 if pick < 0.25 else rnd.uniform(lo, hi)
            msg = codec.encode(name, signals, clamp=True)
            assert codec.recorded_json(msg) == encode_json(codec.recorded_form(codec.decode(msg))), (name, signals)
            checked += 1
    assert checked == 400 * len(codec.message_names())


def test_a_frame_of_an_unknown_id_has_no_straight_json():
    import can
    assert VehicleCanCodec().recorded_json(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)) is None
