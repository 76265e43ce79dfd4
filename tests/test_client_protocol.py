"""Policy-server wire format: round trips of every message, arrays/images/depth, and the error cases."""

import importlib.util
import subprocess
import sys

import msgpack
import numpy as np
import pytest

from streamvln_jax.client import protocol
from streamvln_jax.client.protocol import ProtocolError, decode_message, encode_message


def round_trip(message):
    return decode_message(encode_message(message))


def frame(h=6, w=8, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_every_message_type_round_trips():
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, -3.5]
    messages = [
        {"type": "open", "id": 1, "instruction": "go to the sofa", "image_size": [6, 8], "hfov": 79.0,
         "intrinsics": np.diag([388.19, 388.19, 1.0]), "options": {"pruning": "voxel", "prompt": "streamvln"}},
        {"type": "open_reply", "id": 1, "session": "s0", "image_size": [6, 8], "options": {}},
        {"type": "step", "id": 2, "session": "s0", "step": 0, "rgb": protocol.encode_image(frame()),
         "depth": protocol.encode_depth(np.full((6, 8), 1.5)), "pose": pose},
        {"type": "step_reply", "id": 2, "session": "s0", "actions": [1, 1, 2, 0], "step": 0,
         "timings": {"queue_ms": 0.5, "model_ms": 12.0}},
        {"type": "reset", "id": 3, "session": "s0", "instruction": "now the kitchen"},
        {"type": "reset_reply", "id": 3, "session": "s0", "episode": 1},
        {"type": "close", "id": 4, "session": "s0"},
        {"type": "close_reply", "id": 4, "session": "s0"},
        {"type": "info", "id": 5},
        {"type": "info_reply", "id": 5, "model": "tiny", "sessions_in_use": 1, "max_sessions": 4,
         "config": {"window": 8}, "protocol_version": protocol.PROTOCOL_VERSION},
        protocol.error_message(protocol.UNKNOWN_SESSION, "no session 's9'", "step.session", "step", 6, "s9"),
    ]
    for message in messages:
        decoded = round_trip(message)
        assert decoded["type"] == message["type"]
        assert decoded.get("id") == message.get("id")
    step = round_trip(messages[2])
    np.testing.assert_array_equal(protocol.decode_image(step["rgb"], image_size=[6, 8]), frame())
    np.testing.assert_array_equal(protocol.decode_depth(step["depth"]), np.full((6, 8), 1500, np.uint16))
    np.testing.assert_array_equal(protocol.decode_pose(step["pose"]), pose)
    opened = round_trip(messages[0])
    assert protocol.decode_intrinsics(opened["intrinsics"])[0, 0] == pytest.approx(388.19)


@pytest.mark.parametrize("dtype", protocol.ARRAY_DTYPES)
def test_arrays_keep_dtype_shape_and_values(dtype):
    values = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
    packed = protocol.pack_array(values)
    assert packed["dtype"] == dtype and packed["shape"] == [2, 3, 4]
    back = protocol.unpack_array(msgpack.unpackb(msgpack.packb(packed, use_bin_type=True), raw=False), "x")
    assert back.dtype == values.dtype
    np.testing.assert_array_equal(back, values)


def test_big_endian_input_is_sent_little_endian():
    values = np.arange(5, dtype=">f4")
    packed = protocol.pack_array(values)
    assert packed["data"] == np.arange(5, dtype="<f4").tobytes()
    np.testing.assert_array_equal(protocol.unpack_array(packed, "x"), np.arange(5, dtype=np.float32))


def test_jpeg_and_png_images():
    pytest.importorskip("PIL")
    rgb = np.tile(np.linspace(0, 255, 32, dtype=np.uint8)[None, :, None], (24, 1, 3))
    png = protocol.encode_image(rgb, "png")
    np.testing.assert_array_equal(protocol.decode_image(png), rgb)  # lossless
    jpeg = protocol.encode_image(rgb, "jpeg", quality=95)
    assert len(jpeg["data"]) < rgb.nbytes
    decoded = protocol.decode_image(jpeg, image_size=[24, 32])
    assert np.abs(decoded.astype(int) - rgb).max() <= 8  # recorded JPEG q95 tolerance on a smooth ramp
    depth = np.array([[0.0, 0.2345], [9.9999, 70.0]])
    packed = protocol.encode_depth(depth, "png")
    np.testing.assert_array_equal(protocol.decode_depth(packed), [[0, 234], [10000, 65535]])  # clipped at 65.535 m


def test_depth_conversions():
    mm = np.array([[0, 1], [65535, 1234]], np.uint16)
    np.testing.assert_array_equal(protocol.decode_depth(protocol.encode_depth(mm)), mm)  # uint16 taken as mm
    metres = np.array([[np.nan, -1.0], [0.0015, 2.0]], np.float32)[..., None]
    np.testing.assert_array_equal(protocol.decode_depth(protocol.encode_depth(metres)), [[0, 0], [2, 2000]])


@pytest.mark.parametrize(
    "data, field, code",
    [
        (b"\xc1", "message", protocol.BAD_MESSAGE),  # 0xc1 is never valid msgpack
        (msgpack.packb([1, 2]), "message", protocol.BAD_MESSAGE),
        (msgpack.packb({"type": "dance"}), "type", protocol.BAD_MESSAGE),
        (msgpack.packb({"instruction": "x"}), "type", protocol.BAD_MESSAGE),
        (msgpack.packb({"type": "open", "image_size": [4, 4]}), "open.instruction", protocol.BAD_FIELD),
        (msgpack.packb({"type": "open", "instruction": " ", "image_size": [4, 4]}), "open.instruction",
         protocol.BAD_FIELD),
        (msgpack.packb({"type": "open", "instruction": "go", "image_size": [4]}), "open.image_size",
         protocol.BAD_FIELD),
        (msgpack.packb({"type": "open", "instruction": "go", "image_size": [4, 4], "hfov": "wide"}), "open.hfov",
         protocol.BAD_FIELD),
        (msgpack.packb({"type": "step", "rgb": {}}), "step.session", protocol.BAD_FIELD),
        (msgpack.packb({"type": "step", "session": "a", "rgb": {"encoding": "webp", "data": b""}}),
         "step.rgb.encoding", protocol.BAD_FIELD),
        (msgpack.packb({"type": "step", "session": "a", "rgb": {"encoding": "raw", "data": "text"}}),
         "step.rgb.data", protocol.BAD_FIELD),
        (msgpack.packb({"type": "step", "session": "a", "rgb": {"encoding": "raw", "data": b"", "shape": [0],
                                                                "dtype": "object"}}, use_bin_type=True),
         "step.rgb.dtype", protocol.BAD_FIELD),
        (msgpack.packb({"type": "close", "session": 3}), "close.session", protocol.BAD_FIELD),
        (msgpack.packb({"type": "info", "id": "seven"}), "info.id", protocol.BAD_FIELD),
        (msgpack.packb({"type": "step_reply", "session": "a", "actions": [5], "timings": {}}),
         "step_reply.actions", protocol.BAD_FIELD),
    ],
)
def test_malformed_messages_name_the_field(data, field, code):
    with pytest.raises(ProtocolError) as err:
        decode_message(data)
    assert err.value.field == field and err.value.code == code
    assert field in str(err.value)
    reply = protocol.error_from_exception(err.value, {"type": "step", "id": 9, "session": "a"})
    assert reply["code"] == code and reply["field"] == field and reply["id"] == 9
    decode_message(encode_message(reply))  # the error reply itself is valid on the wire


def test_text_frames_and_oversized_messages_are_rejected():
    with pytest.raises(ProtocolError, match="binary frames"):
        decode_message("{'type': 'info'}")
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode_message(encode_message({"type": "info"}), max_bytes=3)


def test_array_content_errors():
    good = protocol.pack_array(np.zeros((2, 2), np.float32))
    with pytest.raises(ProtocolError, match=r"pose.data: has 16 bytes, shape \[4, 4\] of float32 needs 64"):
        protocol.decode_pose(dict(good, shape=[4, 4]))
    with pytest.raises(ProtocolError, match=r"pose.shape: must have shape in \[\[4, 4\]\]"):
        protocol.decode_pose(good)
    with pytest.raises(ProtocolError, match="pose: must hold finite numbers"):
        protocol.decode_pose(np.full((4, 4), np.nan).tolist())
    with pytest.raises(ProtocolError, match="intrinsics: fx and fy must be positive"):
        protocol.decode_intrinsics(np.zeros((3, 3)).tolist())
    with pytest.raises(ProtocolError, match="rgb.dtype: must have dtype"):
        protocol.decode_image(protocol.pack_array(np.zeros((2, 2, 3), np.float32)))
    with pytest.raises(ProtocolError) as err:
        protocol.decode_image(protocol.encode_image(frame(4, 4)), image_size=[6, 8])
    assert err.value.code == protocol.WRONG_IMAGE_SIZE and err.value.field == "rgb.shape"
    # Pillow is optional in the client distribution ('[images]'): without it JPEG/PNG is a clear error too
    no_pillow = importlib.util.find_spec("PIL") is None
    with pytest.raises(ProtocolError, match="rgb.encoding: JPEG/PNG needs Pillow" if no_pillow else
                       "rgb.data: cannot decode jpeg"):
        protocol.decode_image({"encoding": "jpeg", "data": b"not a jpeg"})
    with pytest.raises(ProtocolError, match="depth encoding must be 'raw' or 'png'"):
        protocol.decode_depth({"encoding": "jpeg", "data": b"x"})
    with pytest.raises(ProtocolError, match="rgb: must be uint8"):
        protocol.encode_image(np.zeros((4, 4), np.uint8))


def test_encode_refuses_python_objects_and_validates():
    with pytest.raises(ProtocolError, match="cannot send a object"):
        encode_message({"type": "info", "extra": object()})
    with pytest.raises(ProtocolError, match="open.image_size: is missing"):
        encode_message({"type": "open", "instruction": "go"})


def test_client_modules_import_without_jax_or_pillow():
    code = ("import sys, streamvln_jax.client.policy_client, streamvln_jax.client.protocol; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'PIL', 'torch', 'flax')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def rigid(angle=0.3, translation=(1.0, -2.0, 0.5)):
    c, s = np.cos(angle), np.sin(angle)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    pose[:3, 3] = translation
    return pose


def sheared():
    pose = rigid()
    pose[0, 1] = 0.2
    return pose


def reflected():
    pose = rigid()
    pose[:, 0] *= -1
    return pose


def test_a_rigid_pose_is_accepted_to_the_tolerance():
    np.testing.assert_array_equal(protocol.decode_pose(protocol.pack_array(rigid())), rigid())
    almost = rigid()
    almost[:3, :3] *= 1 + 0.4 * protocol.POSE_TOLERANCE  # |R^T R - I| = 0.8e-3 after squaring
    protocol.decode_pose(almost.tolist())


@pytest.mark.parametrize("pose, why", [
    (np.zeros((4, 4)), "bottom row"),
    (np.diag([1000.0, 1000.0, 1000.0, 1.0]), "not orthonormal"),
    (sheared(), "not orthonormal"),
    (rigid() * (1 + 2 * protocol.POSE_TOLERANCE), "bottom row"),
    (np.vstack([rigid()[:3], [0.0, 0.0, 0.1, 1.0]]), "bottom row"),
    (reflected(), "reflection"),
])
def test_poses_that_are_not_rigid_transforms_are_refused(pose, why):
    with pytest.raises(ProtocolError, match=f"must be a rigid transform.*{why}") as err:
        protocol.decode_pose(protocol.pack_array(pose), "step.pose")
    assert (err.value.code, err.value.field) == (protocol.BAD_FIELD, "step.pose")


@pytest.mark.parametrize("shape", [[2**32, 2**32], [2**63], [2**64 - 1, 1], [0, 2**63]])
def test_a_shape_whose_byte_count_overflows_int64_is_bad_field(shape):
    message = {"type": "step", "session": "a", "rgb": {"encoding": "raw", "dtype": "uint8", "shape": shape,
                                                       "data": b""}}
    with pytest.raises(ProtocolError) as err:
        protocol.decode_image(decode_message(msgpack.packb(message, use_bin_type=True))["rgb"], "step.rgb")
    assert (err.value.code, err.value.field) == (protocol.BAD_FIELD, "step.rgb.shape"), err.value
