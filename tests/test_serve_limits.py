"""Size limits of what the server decodes, without a model: an over-size message is too_large, an open with an
absurd image_size is bad_field, and JPEG/PNG sizes are read from the file header and refused before any pixel
is decoded (a decompression bomb). Also the helpers the end-to-end tests in test_serve.py send."""

import importlib.util
import struct
import time
import zlib

import msgpack
import numpy as np
import pytest

from streamvln_jax.client import protocol
from streamvln_jax.client.protocol import ProtocolError


def png_claiming(height: int, width: int, depth: bool = False) -> bytes:
    """A PNG whose IHDR says height x width (8-bit RGB, or 16-bit grey for depth) but whose pixel data is a
    few bytes: decoding it would fail (or allocate the claimed size), reading its header costs nothing."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 16 if depth else 8, 0 if depth else 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + chunk(b"IEND", b""))


def jpeg_claiming(height: int, width: int) -> bytes:
    """A real 16x16 JPEG with its SOF0 header patched to say height x width."""
    rgb = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    data = bytearray(protocol.encode_image(rgb, "jpeg")["data"])
    at = data.index(b"\xff\xc0")  # SOF0: marker, length (2), precision (1), height (2), width (2)
    data[at + 5:at + 7] = height.to_bytes(2, "big")
    data[at + 7:at + 9] = width.to_bytes(2, "big")
    return bytes(data)


def packed(data: bytes, encoding: str) -> dict:
    return {"encoding": encoding, "data": data}


def raises(code: str, field: str, call, *args, **kwargs) -> None:
    with pytest.raises(ProtocolError) as err:
        call(*args, **kwargs)
    assert (err.value.code, err.value.field) == (code, field), err.value


# 4000 x 4000 is over our limit (MAX_IMAGE_PIXELS ~ 13.4 M) and under Pillow's own bomb check (89 M pixels), so
# only the header check can answer too_large; 60000 x 60000 trips Pillow's check at open, also too_large.
OVER = (4000, 4000)


def test_the_largest_allowed_frame_fits_one_message():
    """A step of the largest image_size an open accepts, raw RGB + raw depth + pose, with the largest id and
    counter, encoded as PolicyClient.step does, is within MAX_MESSAGE_BYTES; one pixel more is refused at open."""
    pixels = protocol.MAX_IMAGE_PIXELS
    protocol.validate_message({"type": "open", "instruction": "go", "image_size": [1, pixels]})
    raises(protocol.BAD_FIELD, "open.image_size", protocol.validate_message,
           {"type": "open", "instruction": "go", "image_size": [1, pixels + 1]})
    step = {"type": "step", "id": 2**63 - 1, "session": "f" * 16, "step": 2**63 - 1,
            "rgb": protocol.encode_image(np.zeros((1, pixels, 3), np.uint8)),
            "depth": protocol.encode_depth(np.zeros((1, pixels), np.uint16)), "pose": np.eye(4)}
    size = len(protocol.encode_message(step))
    assert protocol.MAX_MESSAGE_BYTES - protocol.STEP_ENVELOPE_BYTES < size <= protocol.MAX_MESSAGE_BYTES, size
    assert OVER[0] * OVER[1] > protocol.MAX_IMAGE_PIXELS > 640 * 480 * 40


# Decoding JPEG/PNG needs Pillow, optional in the client distribution ('[images]'; .ci/run installs it).
needs_pillow = pytest.mark.skipif(importlib.util.find_spec("PIL") is None,
                                  reason="JPEG/PNG decoding needs Pillow (the client's '[images]' extra)")


@needs_pillow
@pytest.mark.parametrize("size, encoding", [(OVER, "png"), (OVER, "jpeg"), ((60000, 60000), "jpeg"),
                                            ((100000, 100000), "png")])
def test_oversize_images_are_refused_from_the_header(size, encoding):
    data = (png_claiming if encoding == "png" else jpeg_claiming)(*size)
    started = time.perf_counter()
    raises(protocol.TOO_LARGE, "step.rgb.data", protocol.decode_image, packed(data, encoding), "step.rgb", (96, 128))
    raises(protocol.TOO_LARGE, "rgb.data", protocol.decode_image, packed(data, encoding))  # no session size
    assert time.perf_counter() - started < 1.0  # nothing was decoded (a 4000 x 4000 decode alone takes longer)


@needs_pillow
def test_oversize_depth_is_refused_from_the_header():
    raises(protocol.TOO_LARGE, "step.depth.data", protocol.decode_depth, packed(png_claiming(*OVER, depth=True),
                                                                                 "png"), "step.depth", (96, 128))


@needs_pillow
def test_a_header_of_the_wrong_size_is_refused_before_decoding():
    # The pixel data is 64 bytes: a decode would fail with bad_field; wrong_image_size means the header decided.
    raises(protocol.WRONG_IMAGE_SIZE, "step.rgb.shape", protocol.decode_image, packed(png_claiming(200, 300), "png"),
           "step.rgb", (96, 128))
    raises(protocol.WRONG_IMAGE_SIZE, "step.depth.shape", protocol.decode_depth,
           packed(png_claiming(200, 300, depth=True), "png"), "step.depth", (96, 128))
    # The right size with broken pixel data gets past the header and fails the decode, naming the data.
    raises(protocol.BAD_FIELD, "step.rgb.data", protocol.decode_image, packed(png_claiming(96, 128), "png"),
           "step.rgb", (96, 128))


@needs_pillow
def test_good_files_still_decode():
    rgb = np.random.default_rng(1).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    np.testing.assert_array_equal(protocol.decode_image(protocol.encode_image(rgb, "png"), "rgb", (96, 128)), rgb)
    depth = np.random.default_rng(2).integers(0, 65535, (96, 128)).astype(np.uint16)
    np.testing.assert_array_equal(protocol.decode_depth(protocol.encode_depth(depth, "png"), "d", (96, 128)), depth)
    jpeg = protocol.decode_image(protocol.encode_image(rgb, "jpeg"), "rgb", (96, 128))
    assert jpeg.shape == (96, 128, 3)


@pytest.mark.parametrize("size, ok", [([480, 640], True), ([3000, 4000], True), ([4096, 4096], False),
                                      ([100000, 100000], False), ([1, 20_000_000], False)])
def test_open_image_size_is_bounded(size, ok):
    message = {"type": "open", "instruction": "go to the door", "image_size": size}
    if ok:
        assert protocol.validate_message(message)["image_size"] == size
    else:
        raises(protocol.BAD_FIELD, "open.image_size", protocol.validate_message, message)


def test_an_oversize_message_is_too_large():
    data = msgpack.packb({"type": "info", "id": 4, "pad": b"\0" * 100})
    raises(protocol.TOO_LARGE, "message", protocol.decode_message, data, max_bytes=len(data) - 1)
    assert protocol.decode_message(data, max_bytes=len(data))["id"] == 4
