"""Wire format of the StreamVLN policy server: msgpack maps over websocket binary frames, never pickle.

Shared by the JAX-free client and the server, so it imports only the stdlib, NumPy and msgpack (Pillow lazily,
for JPEG/PNG only) and runs on Python 3.9. docs/protocol.md describes every message.

Every message is a map with a string `type` and an optional integer `id` that the reply echoes. Requests:
open, step, reset, close, info. Replies: `<request>_reply`, or `error` with a code, a message and the field at
fault. Arrays (pose, intrinsics, raw images, depth) travel as `{"encoding", "dtype", "shape", "data"}`.
"""

from __future__ import annotations

import io
import math
from typing import Any, Callable, Dict, Optional, Sequence, Tuple

import msgpack
import numpy as np

from streamvln_jax.vlnce.actions import NUM_ACTIONS

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # a 640x480 raw RGB + depth frame is ~1.5 MB; websockets' default is 1 MiB
# Room a step message needs besides its pixels (type, id, session, step, the array maps, a packed pose: ~330 B).
STEP_ENVELOPE_BYTES = 4096
# H * W of the largest frame whose raw RGB (3 B a pixel) + depth (2 B) step message fits MAX_MESSAGE_BYTES.
MAX_IMAGE_PIXELS = (MAX_MESSAGE_BYTES - STEP_ENVELOPE_BYTES) // 5
POSE_TOLERANCE = 1e-3  # a pose's |R^T R - I| and bottom-row error may be at most this (rigid transforms only)

# Error codes carried by `error` replies.
BAD_MESSAGE = "bad_message"  # not msgpack, not a map, unknown type
BAD_FIELD = "bad_field"  # a missing or malformed field (the reply's `field` names it)
UNKNOWN_SESSION = "unknown_session"
SESSION_CLOSED = "session_closed"
NO_FREE_SESSION = "no_free_session"
WRONG_IMAGE_SIZE = "wrong_image_size"
OUT_OF_ORDER = "out_of_order"
TOO_LARGE = "too_large"  # a message over MAX_MESSAGE_BYTES, an image over MAX_IMAGE_PIXELS (checked before decoding)
BUSY = "busy"  # the server's queue bound: the request was not accepted; send it again unchanged after a reply
INTERNAL = "internal"
ERROR_CODES = (
    BAD_MESSAGE, BAD_FIELD, UNKNOWN_SESSION, SESSION_CLOSED, NO_FREE_SESSION, WRONG_IMAGE_SIZE, OUT_OF_ORDER,
    TOO_LARGE, BUSY, INTERNAL,
)

IMAGE_ENCODINGS = ("raw", "jpeg", "png")
ARRAY_DTYPES = ("uint8", "uint16", "int32", "int64", "float32", "float64", "bool")


class ProtocolError(ValueError):
    """A malformed message; `field` names the offending field (e.g. `step.rgb.shape`), `code` the error kind."""

    def __init__(self, message: str, field: Optional[str] = None, code: str = BAD_FIELD):
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.code = code
        self.detail = message


# ----------------------------------------------------------------------------------------------------------------
# Field checks used by the schema


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def _check_str(value: Any, field: str) -> None:
    if not isinstance(value, str):
        raise ProtocolError(f"must be a string, got {type(value).__name__}", field)


def _check_text(value: Any, field: str) -> None:
    _check_str(value, field)
    if not value.strip():
        raise ProtocolError("must be a non-empty string", field)


def _check_int(value: Any, field: str) -> None:
    if not _is_int(value):
        raise ProtocolError(f"must be an integer, got {value!r}", field)


def _check_number(value: Any, field: str) -> None:
    if not _is_number(value):
        raise ProtocolError(f"must be a finite number, got {value!r}", field)


def _check_bool(value: Any, field: str) -> None:
    if not isinstance(value, bool):
        raise ProtocolError(f"must be true or false, got {value!r}", field)


def _check_map(value: Any, field: str) -> None:
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ProtocolError("must be a map with string keys", field)


def _check_image_size(value: Any, field: str) -> None:
    if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(_is_int(v) and v > 0 for v in value)):
        raise ProtocolError(f"must be [height, width] positive integers, got {value!r}", field)
    if value[0] * value[1] > MAX_IMAGE_PIXELS:
        raise ProtocolError(f"{value[0]} x {value[1]} exceeds the limit of {MAX_IMAGE_PIXELS} pixels (a raw RGB-D "
                            f"frame must fit one {MAX_MESSAGE_BYTES}-byte message)", field)


def _check_actions(value: Any, field: str) -> None:
    if not isinstance(value, (list, tuple)) or not all(_is_int(a) and 0 <= a < NUM_ACTIONS for a in value):
        raise ProtocolError(f"must be a list of action ids 0..{NUM_ACTIONS - 1}, got {value!r}", field)


def _check_timings(value: Any, field: str) -> None:
    _check_map(value, field)
    for key, number in value.items():
        _check_number(number, f"{field}.{key}")


def _check_packed(value: Any, field: str) -> None:
    """Structure of a packed array or image; contents are checked when unpacked."""
    _check_map(value, field)
    encoding = value.get("encoding", "raw")
    if encoding not in IMAGE_ENCODINGS:
        raise ProtocolError(f"unknown encoding {encoding!r}; expected one of {IMAGE_ENCODINGS}", f"{field}.encoding")
    if not isinstance(value.get("data"), (bytes, bytearray)):
        raise ProtocolError("must be binary data", f"{field}.data")
    if encoding == "raw" or "shape" in value:
        shape = value.get("shape")
        if not isinstance(shape, (list, tuple)) or not all(_is_int(s) and 0 <= s <= MAX_MESSAGE_BYTES for s in shape):
            raise ProtocolError(f"must be a list of integers in 0..{MAX_MESSAGE_BYTES}, got {shape!r}",
                                f"{field}.shape")
    if encoding == "raw" and value.get("dtype") not in ARRAY_DTYPES:
        raise ProtocolError(f"must be one of {ARRAY_DTYPES}, got {value.get('dtype')!r}", f"{field}.dtype")


def _check_matrix(value: Any, field: str) -> None:
    """A packed array or nested lists of numbers."""
    if isinstance(value, dict):
        _check_packed(value, field)
    elif not isinstance(value, (list, tuple)):
        raise ProtocolError("must be a packed array or a nested list of numbers", field)


def _optional(check: Callable[[Any, str], None]) -> Callable[[Any, str], None]:
    def optional_check(value: Any, field: str) -> None:
        if value is not None:
            check(value, field)

    return optional_check


# type -> {field: (required, check)}. Unknown extra fields are allowed (forward compatibility).
SCHEMA: Dict[str, Dict[str, Tuple[bool, Callable[[Any, str], None]]]] = {
    "open": {
        "instruction": (True, _check_text),
        "image_size": (True, _check_image_size),
        "intrinsics": (False, _optional(_check_matrix)),
        "hfov": (False, _optional(_check_number)),
        "options": (False, _optional(_check_map)),
        "protocol_version": (False, _optional(_check_int)),
    },
    "step": {
        "session": (True, _check_str),
        "rgb": (True, _check_packed),
        "depth": (False, _optional(_check_packed)),
        "pose": (False, _optional(_check_matrix)),
        "step": (False, _optional(_check_int)),
    },
    "reset": {"session": (True, _check_str), "instruction": (True, _check_text)},
    "close": {"session": (True, _check_str)},
    "info": {},
    "open_reply": {
        "session": (True, _check_str),
        "image_size": (True, _check_image_size),
        "options": (False, _optional(_check_map)),
        "protocol_version": (False, _optional(_check_int)),
        "instruction_truncated": (False, _optional(_check_bool)),
    },
    "step_reply": {
        "session": (True, _check_str),
        "actions": (True, _check_actions),
        "timings": (True, _check_timings),
        "step": (False, _optional(_check_int)),
    },
    "reset_reply": {"session": (True, _check_str), "episode": (False, _optional(_check_int)),
                    "instruction_truncated": (False, _optional(_check_bool))},
    "close_reply": {"session": (True, _check_str)},
    "info_reply": {
        "model": (True, _check_str),
        "sessions_in_use": (True, _check_int),
        "max_sessions": (True, _check_int),
        "config": (False, _optional(_check_map)),
        "protocol_version": (False, _optional(_check_int)),
    },
    "error": {
        "code": (True, _check_str),
        "message": (True, _check_str),
        "field": (False, _optional(_check_str)),
        "request": (False, _optional(_check_str)),
        "session": (False, _optional(_check_str)),
    },
}
REQUEST_TYPES = ("open", "step", "reset", "close", "info")
REPLY_TYPES = tuple(t for t in SCHEMA if t not in REQUEST_TYPES)


def validate_message(message: Any) -> Dict[str, Any]:
    """Checks a decoded message against SCHEMA; returns it or raises ProtocolError naming the field."""
    if not isinstance(message, dict):
        raise ProtocolError(f"a message must be a map, got {type(message).__name__}", "message", BAD_MESSAGE)
    kind = message.get("type")
    if kind not in SCHEMA:
        raise ProtocolError(f"unknown message type {kind!r}; expected one of {tuple(SCHEMA)}", "type", BAD_MESSAGE)
    if "id" in message and message["id"] is not None and not _is_int(message["id"]):
        raise ProtocolError(f"must be an integer, got {message['id']!r}", f"{kind}.id")
    for name, (required, check) in SCHEMA[kind].items():
        if name not in message:
            if required:
                raise ProtocolError("is missing", f"{kind}.{name}")
            continue
        check(message[name], f"{kind}.{name}")
    return message


# ----------------------------------------------------------------------------------------------------------------
# Bytes <-> messages


def _to_wire(value: Any) -> Any:
    """NumPy arrays become packed arrays and NumPy scalars plain numbers, recursively through maps and lists."""
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, np.ndarray):
        return pack_array(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def _refuse(value: Any) -> Any:
    raise ProtocolError(f"cannot send a {type(value).__name__} (only msgpack types and NumPy arrays)", "message",
                        BAD_MESSAGE)


def encode_message(message: Dict[str, Any]) -> bytes:
    """Validates and packs one message (so our own bugs fail before they reach the wire). NumPy arrays anywhere
    in it are packed as {encoding: raw, dtype, shape, data}."""
    wire = validate_message(_to_wire(message))
    return msgpack.packb(wire, default=_refuse, use_bin_type=True)


def decode_message(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> Dict[str, Any]:
    """Unpacks and validates one message; raises ProtocolError (code bad_message / bad_field) naming the field."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("messages must be binary frames (msgpack), not text", "message", BAD_MESSAGE)
    if len(data) > max_bytes:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {max_bytes}", "message", TOO_LARGE)
    try:
        message = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)
    except Exception as err:  # msgpack raises several unrelated types (ExtraData, ValueError, FormatError, ...)
        raise ProtocolError(f"not a valid msgpack message ({type(err).__name__}: {err})", "message",
                            BAD_MESSAGE) from None
    return validate_message(message)


def error_message(code: str, message: str, field: Optional[str] = None, request: Optional[str] = None,
                  request_id: Optional[int] = None, session: Optional[str] = None) -> Dict[str, Any]:
    """An `error` reply; `code` is one of ERROR_CODES."""
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}")
    reply: Dict[str, Any] = {"type": "error", "code": code, "message": message, "field": field, "request": request}
    if request_id is not None:
        reply["id"] = request_id
    if session is not None:
        reply["session"] = session
    return reply


def error_from_exception(err: ProtocolError, request: Any = None) -> Dict[str, Any]:
    """The reply for a ProtocolError raised while handling `request` (the decoded message, if any)."""
    request = request if isinstance(request, dict) else {}
    request_id = request.get("id") if _is_int(request.get("id")) else None
    kind = request.get("type") if isinstance(request.get("type"), str) else None
    session = request.get("session") if isinstance(request.get("session"), str) else None
    return error_message(err.code, err.detail, err.field, kind, request_id, session)


# ----------------------------------------------------------------------------------------------------------------
# Arrays and images


def pack_array(array) -> Dict[str, Any]:
    """{encoding: raw, dtype, shape, data}; little-endian C order."""
    array = np.asarray(array)
    if array.dtype.name not in ARRAY_DTYPES:
        raise ProtocolError(f"dtype {array.dtype} cannot be sent; use one of {ARRAY_DTYPES}", "array.dtype")
    little = array.astype(array.dtype.newbyteorder("<"), copy=False)
    return {"encoding": "raw", "dtype": array.dtype.name, "shape": list(array.shape),
            "data": np.ascontiguousarray(little).tobytes()}


def unpack_array(obj: Any, field: str, dtypes: Optional[Sequence[str]] = None,
                 shapes: Optional[Sequence[Tuple[int, ...]]] = None) -> np.ndarray:
    """A packed raw array (or nested lists of numbers) -> ndarray; checks dtype and shape when given."""
    if isinstance(obj, (list, tuple)):
        try:
            array = np.asarray(obj, dtype=np.float64)
        except (TypeError, ValueError):
            raise ProtocolError("must be a rectangular nested list of numbers", field) from None
    else:
        _check_packed(obj, field)
        if obj.get("encoding", "raw") != "raw":
            raise ProtocolError("arrays must use encoding 'raw'", f"{field}.encoding")
        dtype = np.dtype(obj["dtype"]).newbyteorder("<")
        shape = tuple(int(s) for s in obj["shape"])
        expected = math.prod(shape) * dtype.itemsize  # Python ints: a huge shape cannot wrap around
        if len(obj["data"]) != expected:
            raise ProtocolError(f"has {len(obj['data'])} bytes, shape {list(shape)} of {obj['dtype']} needs "
                                f"{expected}", f"{field}.data")
        array = np.frombuffer(obj["data"], dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))
    if dtypes is not None and array.dtype.name not in dtypes:
        raise ProtocolError(f"must have dtype in {tuple(dtypes)}, got {array.dtype.name}", f"{field}.dtype")
    if shapes is not None and tuple(array.shape) not in [tuple(s) for s in shapes]:
        raise ProtocolError(f"must have shape in {[list(s) for s in shapes]}, got {list(array.shape)}",
                            f"{field}.shape")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ProtocolError("must hold finite numbers", field)
    return array


def _pillow(field: str):
    try:
        from PIL import Image
    except ImportError:
        raise ProtocolError("JPEG/PNG needs Pillow; install it or send encoding 'raw'", field) from None
    return Image


def encode_image(rgb, encoding: str = "raw", quality: int = 90) -> Dict[str, Any]:
    """uint8 RGB [H, W, 3] -> packed image. JPEG and PNG use Pillow (imported only for them)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ProtocolError(f"must be uint8 [H, W, 3], got {rgb.dtype} {list(rgb.shape)}", "rgb")
    if encoding == "raw":
        return pack_array(rgb)
    if encoding not in IMAGE_ENCODINGS:
        raise ProtocolError(f"unknown encoding {encoding!r}; expected one of {IMAGE_ENCODINGS}", "rgb.encoding")
    image = _pillow("rgb.encoding").fromarray(np.ascontiguousarray(rgb))
    buffer = io.BytesIO()
    if encoding == "jpeg":
        image.save(buffer, format="JPEG", quality=quality)
    else:
        image.save(buffer, format="PNG")
    return {"encoding": encoding, "dtype": "uint8", "shape": list(rgb.shape), "data": buffer.getvalue()}


def decode_image(obj: Any, field: str = "rgb", image_size: Optional[Sequence[int]] = None) -> np.ndarray:
    """Packed image -> uint8 [H, W, 3]; `image_size` [H, W] is checked (code wrong_image_size)."""
    _check_packed(obj, field)
    encoding = obj.get("encoding", "raw")
    if encoding == "raw":
        rgb = unpack_array(obj, field, dtypes=("uint8",))
    else:
        rgb = _decode_file(obj["data"], encoding, field, image_size, lambda image: np.asarray(image.convert("RGB")))
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ProtocolError(f"must be [H, W, 3], got {list(rgb.shape)}", f"{field}.shape")
    _check_size(rgb.shape[:2], image_size, field)
    return rgb


def _decode_file(data: bytes, encoding: str, field: str, image_size: Optional[Sequence[int]],
                 convert: Callable[[Any], np.ndarray]) -> np.ndarray:
    """A JPEG / PNG file -> array by `convert(PIL image)`. Its size is read from the header and checked (limit:
    too_large, session size: wrong_image_size) before any pixel is decoded, so a small file that would inflate
    to gigabytes (a decompression bomb) costs nothing."""
    Image = _pillow(f"{field}.encoding")
    try:
        image = Image.open(io.BytesIO(data))
    except Image.DecompressionBombError as err:  # Pillow's own, far larger limit
        raise ProtocolError(f"the {encoding} image is too large to decode ({err})", f"{field}.data",
                            TOO_LARGE) from None
    except Exception as err:  # Pillow raises UnidentifiedImageError, OSError, SyntaxError, ...
        raise ProtocolError(f"cannot decode {encoding} data ({err})", f"{field}.data") from None
    with image:
        width, height = image.size
        if width * height > MAX_IMAGE_PIXELS:
            raise ProtocolError(f"the {encoding} header says {height} x {width}, over the limit of {MAX_IMAGE_PIXELS} "
                                "pixels; not decoded", f"{field}.data", TOO_LARGE)
        _check_size((height, width), image_size, field)
        try:
            return convert(image)
        except Exception as err:  # truncated or corrupt pixel data
            raise ProtocolError(f"cannot decode {encoding} data ({err})", f"{field}.data") from None


def _check_size(got: Sequence[int], image_size: Optional[Sequence[int]], field: str) -> None:
    if image_size is not None and tuple(got) != tuple(image_size):
        raise ProtocolError(f"image is {list(got)} but the session was opened with image_size {list(image_size)}",
                            f"{field}.shape", WRONG_IMAGE_SIZE)


def encode_depth(depth, encoding: str = "raw") -> Dict[str, Any]:
    """Depth as uint16 millimetres [H, W]: float input is metres (rounded, clipped to 0..65.535 m, NaN -> 0);
    uint16 input is taken as millimetres already. PNG (16-bit, lossless) uses Pillow."""
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise ProtocolError(f"must be [H, W] (or [H, W, 1]), got {list(depth.shape)}", "depth")
    if depth.dtype != np.uint16:
        if depth.dtype.kind not in "fiu":
            raise ProtocolError(f"must be float metres or uint16 millimetres, got {depth.dtype}", "depth")
        metres = np.nan_to_num(depth.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        depth = np.clip(np.rint(metres * 1000.0), 0, 65535).astype(np.uint16)
    if encoding == "raw":
        return pack_array(depth)
    if encoding != "png":
        raise ProtocolError(f"depth encoding must be 'raw' or 'png', got {encoding!r}", "depth.encoding")
    image = _pillow("depth.encoding").fromarray(depth.astype("<u2"))  # mode I;16
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return {"encoding": "png", "dtype": "uint16", "shape": list(depth.shape), "data": buffer.getvalue()}


def decode_depth(obj: Any, field: str = "depth", image_size: Optional[Sequence[int]] = None) -> np.ndarray:
    """Packed depth -> uint16 millimetres [H, W] (divide by 1000 for metres)."""
    _check_packed(obj, field)
    encoding = obj.get("encoding", "raw")
    if encoding == "raw":
        depth = unpack_array(obj, field, dtypes=("uint16",))
    elif encoding == "png":
        depth = _decode_file(obj["data"], "png", field, image_size, lambda image: np.asarray(image).astype(np.uint16))
    else:
        raise ProtocolError("depth encoding must be 'raw' or 'png' (JPEG is lossy)", f"{field}.encoding")
    if depth.ndim != 2:
        raise ProtocolError(f"must be [H, W], got {list(depth.shape)}", f"{field}.shape")
    _check_size(depth.shape, image_size, field)
    return depth


def decode_pose(obj: Any, field: str = "pose") -> np.ndarray:
    """4x4 camera-to-world float64 matrix, checked to be rigid (`check_rigid`)."""
    pose = unpack_array(obj, field, shapes=[(4, 4)]).astype(np.float64)
    check_rigid(pose, field)
    return pose


def check_rigid(pose: np.ndarray, field: str = "pose", tolerance: float = POSE_TOLERANCE) -> None:
    """A rotation and a translation: bottom row [0, 0, 0, 1] and |R^T R - I| within `tolerance`, det R > 0.
    Depth pruning projects points with it, so a scaled, sheared or zero matrix would silently prune wrong."""
    bottom = np.abs(pose[3] - (0.0, 0.0, 0.0, 1.0)).max()
    if bottom > tolerance:
        raise ProtocolError(f"must be a rigid transform: the bottom row is {pose[3].tolist()}, not [0, 0, 0, 1]",
                            field)
    rotation = pose[:3, :3]
    error = np.abs(rotation.T @ rotation - np.eye(3)).max()
    if error > tolerance:
        raise ProtocolError(f"must be a rigid transform: the 3x3 rotation is not orthonormal (max |R^T R - I| = "
                            f"{error:.3g} > {tolerance:g}; scaled or sheared?)", field)
    if np.linalg.det(rotation) < 0:
        raise ProtocolError("must be a rigid transform: the 3x3 rotation is a reflection (det -1)", field)


def decode_intrinsics(obj: Any, field: str = "intrinsics") -> np.ndarray:
    """3x3 or 4x4 pinhole matrix -> 3x3 float64 (fx, fy on the diagonal, cx, cy in the last column)."""
    matrix = unpack_array(obj, field, shapes=[(3, 3), (4, 4)]).astype(np.float64)
    matrix = matrix[:3, :3]
    if matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise ProtocolError(f"fx and fy must be positive, got {matrix[0, 0]}, {matrix[1, 1]}", field)
    return matrix
