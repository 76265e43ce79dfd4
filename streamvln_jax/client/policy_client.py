"""Synchronous, JAX-free client of the StreamVLN policy server.

Imports only NumPy, msgpack and websockets (Pillow only if you ask for JPEG/PNG), and runs on Python >= 3.9, so
it works inside habitat's conda environment or on a robot. One client holds one websocket connection and at most
one open session at a time; use several clients for several robots.
"""

from __future__ import annotations

import itertools
import time
from typing import Any, Dict, Optional, Sequence

import numpy as np

from streamvln_jax.client import protocol


class ServerError(RuntimeError):
    """The server answered with an `error` reply; `code` and `field` say what it rejected. `retryable`: the
    request was not accepted (code busy) and the same request may be sent again later."""

    def __init__(self, reply: Dict[str, Any]):
        self.code = reply.get("code")
        self.field = reply.get("field")
        self.reply = reply
        self.retryable = self.code == protocol.BUSY
        where = f" ({self.field})" if self.field else ""
        super().__init__(f"server error {self.code}{where}: {reply.get('message')}")


class ServerTimeout(TimeoutError):
    """No reply within the client's timeout: treat the robot's last action as stale (see docs/robot_integration.md)."""


BUSY_BACKOFF_S = 0.01  # first wait before resending a request answered busy; doubled up to the maximum
BUSY_BACKOFF_MAX_S = 0.5


class PolicyClient:
    """`open` an episode, `step` it frame by frame, `reset` for a new instruction, `close` when done.

    rgb_encoding: "raw" (no dependencies, ~0.9 MB per 640x480 frame), "jpeg" or "png" (need Pillow).
    depth_encoding: "raw" or "png". timeout: seconds to wait for each reply (and for the connection).
    A `busy` reply (the server's queues are full) is retried with backoff for up to `timeout` seconds, then
    raised as a ServerError with `retryable` set.
    """

    def __init__(self, url: str, timeout: float = 30.0, rgb_encoding: str = "raw", depth_encoding: str = "raw",
                 jpeg_quality: int = 90, max_message_bytes: int = protocol.MAX_MESSAGE_BYTES):
        from websockets.sync.client import connect  # imported here so `protocol` users need no websockets

        if rgb_encoding not in protocol.IMAGE_ENCODINGS:
            raise ValueError(f"rgb_encoding must be one of {protocol.IMAGE_ENCODINGS}, got {rgb_encoding!r}")
        if depth_encoding not in ("raw", "png"):
            raise ValueError(f"depth_encoding must be 'raw' or 'png', got {depth_encoding!r}")
        self.url = url
        self.timeout = timeout
        self.rgb_encoding = rgb_encoding
        self.depth_encoding = depth_encoding
        self.jpeg_quality = jpeg_quality
        self.session: Optional[str] = None
        self.image_size: Optional[Sequence[int]] = None
        self.steps = 0
        self.instruction_truncated = False  # the server cut the last open/reset instruction to its token budget
        self._ids = itertools.count(1)
        connection = connect(url, open_timeout=timeout, close_timeout=min(timeout, 5.0),
                             max_size=max_message_bytes, compression=None)
        # Entering the context is how websockets >= 17 marks a directly held connection as intended; older
        # versions return the same connection from __enter__. disconnect() closes it.
        self._connection = connection.__enter__()

    # --------------------------------------------------------------------------------------------------------
    # Requests

    def open(self, instruction: str, image_size: Sequence[int], intrinsics=None, hfov: Optional[float] = None,
             options: Optional[Dict[str, Any]] = None) -> str:
        """Starts an episode; image_size is [height, width]; intrinsics a 3x3/4x4 matrix or hfov in degrees.
        Returns the session id."""
        if self.session is not None:
            raise RuntimeError(f"session {self.session} is still open; close() or reset() it first")
        request: Dict[str, Any] = {
            "type": "open", "instruction": instruction, "image_size": [int(v) for v in image_size],
            "protocol_version": protocol.PROTOCOL_VERSION,
        }
        if intrinsics is not None:
            request["intrinsics"] = np.asarray(intrinsics, dtype=np.float64)
        if hfov is not None:
            request["hfov"] = float(hfov)
        if options:
            request["options"] = dict(options)
        reply = self._request(request)
        self.session, self.image_size, self.steps = reply["session"], reply["image_size"], 0
        self.instruction_truncated = bool(reply.get("instruction_truncated", False))
        return self.session

    def step(self, rgb, depth=None, pose=None) -> Dict[str, Any]:
        """Sends one frame: rgb uint8 [H, W, 3]; depth float metres or uint16 millimetres [H, W]; pose 4x4
        camera-to-world. Returns {"actions": [ids], "timings": {...}, "step": n}; actions may hold up to 4 ids."""
        session = self._require_session()
        request: Dict[str, Any] = {
            "type": "step", "session": session, "step": self.steps,
            "rgb": protocol.encode_image(rgb, self.rgb_encoding, self.jpeg_quality),
        }
        if depth is not None:
            request["depth"] = protocol.encode_depth(depth, self.depth_encoding)
        if pose is not None:
            request["pose"] = np.asarray(pose, dtype=np.float64)
        reply = self._request(request)
        self.steps += 1
        return {"actions": list(reply["actions"]), "timings": dict(reply["timings"]), "step": reply.get("step")}

    def reset(self, instruction: str) -> None:
        """Starts a new episode in the same session with a new instruction (memory and cache cleared).
        `instruction_truncated` then says whether the server had to cut it to agent.max_instruction_tokens."""
        reply = self._request({"type": "reset", "session": self._require_session(), "instruction": instruction})
        self.steps = 0
        self.instruction_truncated = bool(reply.get("instruction_truncated", False))

    def close(self) -> None:
        """Closes the session (its row is freed on the server); the connection stays open for another `open`."""
        if self.session is None:
            return
        try:
            self._request({"type": "close", "session": self.session})
        except ServerError as err:
            if err.code not in (protocol.UNKNOWN_SESSION, protocol.SESSION_CLOSED):
                raise  # a session the server already dropped (idle timeout) is closed as far as we care
        finally:
            self.session = None

    def info(self) -> Dict[str, Any]:
        """Server health: model, config, sessions in use, max sessions, protocol version."""
        return self._request({"type": "info"})

    def disconnect(self) -> None:
        """Closes the session if one is open, then the websocket."""
        try:
            if self.session is not None:
                self.close()
        except (ConnectionError, ServerTimeout):
            pass  # the server is gone; it frees the session when the connection drops
        finally:
            self._connection.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc_info) -> None:
        self.disconnect()

    # --------------------------------------------------------------------------------------------------------
    # Transport

    def _require_session(self) -> str:
        if self.session is None:
            raise RuntimeError("no open session; call open() first")
        return self.session

    def _request(self, request: Dict[str, Any]) -> Dict[str, Any]:
        """Sends `request` and returns its reply; a busy request is sent again (unchanged but for its id)."""
        deadline = time.monotonic() + self.timeout
        backoff = BUSY_BACKOFF_S
        while True:
            try:
                return self._send_and_receive(request)
            except ServerError as err:
                if not err.retryable or time.monotonic() + backoff > deadline:
                    raise
            time.sleep(backoff)
            backoff = min(2 * backoff, BUSY_BACKOFF_MAX_S)

    def _send_and_receive(self, request: Dict[str, Any]) -> Dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        request["id"] = next(self._ids)
        try:
            self._connection.send(protocol.encode_message(request))
            while True:
                reply = self._receive(request)
                if reply is not None:
                    return reply
        except ConnectionClosed as err:
            raise ConnectionError(f"connection to {self.url} closed during {request['type']}: {err}") from None

    def _receive(self, request: Dict[str, Any]) -> Optional[Dict[str, Any]]:
        """The reply to `request`, or None for a stale reply to an earlier request."""
        reply_type = request["type"] + "_reply"
        try:
            data = self._connection.recv(timeout=self.timeout)
        except TimeoutError:
            raise ServerTimeout(f"no reply to {request['type']} within {self.timeout} s from {self.url}") from None
        reply = protocol.decode_message(data)
        if reply.get("id") not in (None, request["id"]):
            return None  # a late reply to an earlier request that timed out
        if reply["type"] == "error":
            raise ServerError(reply)
        if reply["type"] != reply_type:
            raise protocol.ProtocolError(f"expected {reply_type}, got {reply['type']}", "type", protocol.BAD_MESSAGE)
        return reply
