"""The websocket policy server: many sessions share one batched `StreamingAgent` state.

This module is the connection side: each connection's requests are checked and answered in request order;
frames are decoded and resized in a small thread pool; then the `Batcher` (serve/batcher.py) runs them with
every other session's on the agent in its model thread, so the event loop keeps answering while the model
runs. Every bad request gets an `error` reply naming the field; the connection and the other sessions go on.
Admission bounds memory and keeps sessions fair: a session may have `max_queued_steps` requests unanswered,
all sessions' queued frames may hold `max_queued_mb`; a step beyond either is answered `busy` (not accepted,
nothing else changes) before it is decoded, and its connection is read again once the session has room.
docs/protocol.md is the wire format.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Dict, Optional

import msgpack

from streamvln_jax.client import protocol
from streamvln_jax.client.protocol import ProtocolError
from streamvln_jax.serve import observations
from streamvln_jax.serve.batcher import Batcher
from streamvln_jax.serve.sessions import Session, SessionTable

log = logging.getLogger("streamvln_jax.serve")


# Frames up to this size are read and answered (too_large above the protocol's limit); a larger one closes the
# connection (websocket code 1009), since the transport must buffer a whole message before it can be answered.
TRANSPORT_MAX_BYTES = 2 * protocol.MAX_MESSAGE_BYTES
# Replies a connection may have waiting to be sent; beyond it the server stops reading that connection until
# the client reads (TCP backpressure), so a client that sends without reading cannot grow the server.
REPLY_BACKLOG = 256


class PolicyServer:
    """`PolicyServer(agent, model_name)`; `await server.serve(host, port)` runs until `stop()`."""

    def __init__(self, agent, model_name: str = "streamvln", batch_window_ms: float = 5.0,
                 idle_timeout_s: float = 300.0, prep_threads: int = 2, max_queued_steps: int = 8,
                 max_queued_mb: float = 512.0):
        if batch_window_ms < 0 or idle_timeout_s <= 0 or max_queued_steps < 1 or max_queued_mb <= 0:
            raise ValueError("batch_window_ms must be >= 0, idle_timeout_s > 0, max_queued_steps >= 1 and "
                             "max_queued_mb > 0")
        self.agent = agent
        self.model_name = model_name
        self.size = agent.config.model.vision.image_size
        self.pruning = agent.config.agent.pruning  # != "none": depth and pose are needed every step
        self.batch_window_s = batch_window_ms / 1000.0
        self.idle_timeout_s = idle_timeout_s
        self.max_queued_steps = max_queued_steps
        self.max_queued_mb = max_queued_mb
        self.max_queued_bytes = int(max_queued_mb * 2**20)
        self.queued_bytes = 0  # the prepared frames of every accepted, unanswered step
        self.sessions = SessionTable(agent.batch_size)
        self.batcher = Batcher(agent, self.sessions, self.batch_window_s)
        self._prep_pool = ThreadPoolExecutor(max(1, prep_threads), thread_name_prefix="streamvln-prep")
        self._connections = itertools.count(1)
        self._stopped: Optional[asyncio.Event] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self.port: Optional[int] = None

    @property
    def state(self):
        """The batched agent state (owned by the batcher's model thread)."""
        return self.batcher.state

    @property
    def stats(self) -> Dict[str, int]:
        return self.batcher.stats

    # ------------------------------------------------------------------------------------------ lifecycle

    def warm_up(self) -> None:
        """Compiles what serving runs before the port opens, so no client waits for XLA (Batcher.warm_up)."""
        self.batcher.warm_up()

    async def serve(self, host: str = "127.0.0.1", port: int = 8000,
                    started: Optional[Callable[[int], None]] = None) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        workers = [self.batcher.start(), asyncio.create_task(self._reaper())]
        try:
            # Above the protocol's limit (a raw 640x480 RGB-D frame is > websockets' 1 MiB), so an over-size
            # message is answered too_large instead of closing the connection.
            async with serve(self._handle, host, port, max_size=TRANSPORT_MAX_BYTES,
                             compression=None) as server:
                self.port = server.sockets[0].getsockname()[1]
                if started is not None:
                    started(self.port)
                await self._stopped.wait()
        finally:
            for task in workers:
                task.cancel()
            await asyncio.gather(*workers, return_exceptions=True)
            self.batcher.shutdown()
            self._prep_pool.shutdown(wait=True)

    def stop(self) -> None:
        """Thread-safe: ends `serve`."""
        if self._loop is not None and self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)

    # ------------------------------------------------------------------------------------------ connections

    async def _handle(self, connection) -> None:
        from websockets.exceptions import ConnectionClosed

        conn = next(self._connections)
        replies: asyncio.Queue = asyncio.Queue(REPLY_BACKLOG)
        sender = asyncio.create_task(self._send_replies(connection, replies))
        try:
            async for data in connection:
                await replies.put(await self._accept(conn, data))
        except ConnectionClosed:
            pass
        finally:
            for session in self.sessions.of_connection(conn):
                self.sessions.close(session, "dropped with its connection")
            sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)

    async def _send_replies(self, connection, replies: asyncio.Queue) -> None:
        from websockets.exceptions import ConnectionClosed

        while True:
            future = await replies.get()
            reply = await future
            try:
                await connection.send(protocol.encode_message(reply))
            except ConnectionClosed:
                return

    def _done(self, reply: Dict[str, Any]) -> asyncio.Future:
        future = self._loop.create_future()
        future.set_result(reply)
        return future

    async def _accept(self, conn: int, data) -> asyncio.Future:
        """Checks and queues one request; returns the future of its reply (already done for errors)."""
        received = time.perf_counter()
        message = None
        try:
            message = protocol.decode_message(data)
            if message["type"] not in protocol.REQUEST_TYPES:
                raise ProtocolError(f"{message['type']!r} is a reply, not a request; send one of "
                                    f"{protocol.REQUEST_TYPES}", "type", protocol.BAD_MESSAGE)
            handler = getattr(self, "_on_" + message["type"])
            return await handler(conn, message, received)
        except ProtocolError as err:
            return self._done(protocol.error_from_exception(err, message if message else _peek(data)))
        except Exception as err:  # a bug of ours: answer it, keep the connection and the other sessions
            log.exception("internal error handling a request")
            return self._done(protocol.error_from_exception(
                ProtocolError(f"{type(err).__name__}: {err}", None, protocol.INTERNAL), message or _peek(data)))

    # ------------------------------------------------------------------------------------------ requests

    async def _on_info(self, conn: int, message: dict, received: float) -> asyncio.Future:
        from streamvln_jax.config import to_dict

        return self._done(_with_id({
            "type": "info_reply", "model": self.model_name, "sessions_in_use": self.sessions.in_use,
            "max_sessions": self.sessions.max_sessions, "config": to_dict(self.agent.config),
            "protocol_version": protocol.PROTOCOL_VERSION, "batch_window_ms": self.batch_window_s * 1000.0,
            "stats": dict(self.stats),
        }, message))

    async def _on_open(self, conn: int, message: dict, received: float) -> asyncio.Future:
        version = message.get("protocol_version")
        if version is not None and version != protocol.PROTOCOL_VERSION:
            raise ProtocolError(f"this server speaks protocol {protocol.PROTOCOL_VERSION}, not {version}",
                                "open.protocol_version")
        options = self._check_options(message.get("options") or {})
        image_size = tuple(message["image_size"])
        matrix = message.get("intrinsics")
        matrix = None if matrix is None else protocol.decode_intrinsics(matrix, "open.intrinsics")
        hfov = message.get("hfov")
        if hfov is not None and not 0.0 < hfov < 180.0:
            raise ProtocolError(f"must be in (0, 180) degrees, got {hfov}", "open.hfov")
        intrinsics = observations.session_intrinsics(image_size, matrix, hfov, self.size)
        instruction = _checked_instruction(message["instruction"], "open.instruction")
        session = self.sessions.open(conn, image_size, intrinsics, instruction)
        reply = {"type": "open_reply", "session": session.id, "image_size": list(image_size), "options": options,
                 "protocol_version": protocol.PROTOCOL_VERSION}
        return self._held(session, self.batcher.reset(session, instruction, "open", _with_id(reply, message)))

    async def _on_reset(self, conn: int, message: dict, received: float) -> asyncio.Future:
        session = self.sessions.get(message["session"], conn, "reset.session")
        instruction = _checked_instruction(message["instruction"], "reset.instruction")
        session.touch()
        session.next_step = 0
        session.episode += 1
        reply = _with_id({"type": "reset_reply", "session": session.id, "episode": session.episode}, message)
        return self._held(session, self.batcher.reset(session, instruction, "reset", reply))

    async def _on_close(self, conn: int, message: dict, received: float) -> asyncio.Future:
        session = self.sessions.get(message["session"], conn, "close.session")
        self.sessions.close(session)  # queued steps of it are answered session_closed by the batcher
        return self._done(_with_id({"type": "close_reply", "session": session.id}, message))

    async def _on_step(self, conn: int, message: dict, received: float) -> asyncio.Future:
        session = self.sessions.get(message["session"], conn, "step.session")
        session.touch()
        step = message.get("step")
        if step is not None and step != session.next_step:
            raise ProtocolError(f"expected step {session.next_step} (steps count from 0 after open/reset), got "
                                f"{step}", "step.step", protocol.OUT_OF_ORDER)
        try:
            frame_bytes = self._admit(session, message)
        except ProtocolError:
            # The connection is not read further until the session has room: a flood costs the server one busy
            # reply per answered step, not a spin. The busy reply is not delayed by it: replies keep request
            # order, so it follows the replies of the requests still queued anyway.
            session.answered.clear()
            await session.answered.wait()
            raise
        release = self._hold(session, frame_bytes)
        try:
            rgb, depth, pose = await self._loop.run_in_executor(self._prep_pool, self._prepare, session, message)
            if session.closed:
                raise ProtocolError(f"session {session.id} was closed while its frame was decoded", "step.session",
                                    protocol.SESSION_CLOSED)
        except BaseException:
            release()
            raise
        reply = self.batcher.step(session, message.get("id"), rgb, depth, pose, received)
        reply.add_done_callback(lambda _: release())
        return reply

    def _admit(self, session: Session, message: dict) -> int:
        """The bytes the step's prepared frame will hold while queued, or `busy` when the session or the server
        has no room for it (checked before decoding, so a flood costs no decoding). A session's first unanswered
        request is always admitted: a client that waits for each reply is never refused, whatever the others
        queue, and all queued frames hold at most max_queued_bytes plus one frame per session."""
        if session.pending >= self.max_queued_steps:
            raise self._busy(f"session {session.id} has {session.pending} requests unanswered, the limit "
                             f"(--max-queued-steps {self.max_queued_steps})")
        s = self.size  # what the prepared frame holds: uint8 RGB, float32 depth, float64 pose
        frame_bytes = (s * s * 3 + (s * s * 4 if message.get("depth") is not None else 0)
                       + (16 * 8 if message.get("pose") is not None else 0))
        if session.pending and self.queued_bytes + frame_bytes > self.max_queued_bytes:
            raise self._busy(f"the queued frames of all sessions hold {self.queued_bytes / 2**20:.1f} MiB, the "
                             f"limit (--max-queued-mb {self.max_queued_mb:g})")
        return frame_bytes

    def _busy(self, why: str) -> ProtocolError:
        self.stats["busy"] = self.stats.get("busy", 0) + 1
        return ProtocolError(f"{why}; send this step again after a reply", "step", protocol.BUSY)

    def _hold(self, session: Session, frame_bytes: int) -> Callable[[], None]:
        """Counts one accepted request of `session` (and its frame's bytes) until the returned call, made once
        when the request is answered, releases it."""
        session.pending += 1
        self.queued_bytes += frame_bytes

        def release() -> None:
            session.pending -= 1
            self.queued_bytes -= frame_bytes
            session.answered.set()

        return release

    def _held(self, session: Session, reply: asyncio.Future) -> asyncio.Future:
        """`reply` of an open / reset, with the session's request counted until it is done."""
        release = self._hold(session, 0)
        reply.add_done_callback(lambda _: release())
        return reply

    def _prepare(self, session: Session, message: dict):
        """Decodes and resizes one frame (prep thread); wrong sizes raise wrong_image_size."""
        rgb = protocol.decode_image(message["rgb"], "step.rgb", session.image_size)
        if self.pruning != "none":
            for name in ("depth", "pose"):
                if message.get(name) is None:
                    raise ProtocolError(f"is required: this server runs agent.pruning={self.pruning!r}",
                                        f"step.{name}")
        depth = message.get("depth")
        if depth is not None:
            depth = observations.prepare_depth(protocol.decode_depth(depth, "step.depth", session.image_size),
                                               self.size)
        pose = message.get("pose")
        pose = None if pose is None else protocol.decode_pose(pose, "step.pose")
        return observations.prepare_rgb(rgb, self.size), depth, pose

    def _check_options(self, options: dict) -> dict:
        """Agent options are static for this server's agent: a different value is an error naming it."""
        from streamvln_jax.config import to_dict

        current = to_dict(self.agent.config.agent)
        for name, value in options.items():
            if name not in current:
                raise ProtocolError(f"unknown option; options are AgentConfig fields {sorted(current)}",
                                    f"open.options.{name}")
            if _normalised(value) != _normalised(current[name]):
                raise ProtocolError(f"this server runs {name}={current[name]!r} for all sessions; start a server "
                                    f"with --config agent.{name}={value} for that", f"open.options.{name}")
        return current

    async def _reaper(self) -> None:
        """Closes sessions idle for longer than the timeout (their later requests get unknown_session)."""
        period = min(1.0, self.idle_timeout_s / 4)
        while True:
            await asyncio.sleep(period)
            for session in self.sessions.idle(self.idle_timeout_s):
                log.info("session %s timed out", session.id)
                self.sessions.close(session, f"timed out after {self.idle_timeout_s:g} s idle")


def _checked_instruction(instruction: str, field: str) -> str:
    """The instruction, or bad_field when it holds a special or placeholder string (dialogue.check_instruction,
    the rule training applies to its data)."""
    from streamvln_jax.text.dialogue import check_instruction

    try:
        check_instruction(instruction)
    except ValueError as err:
        raise ProtocolError(str(err), field) from None
    return instruction


def _normalised(value):
    return list(value) if isinstance(value, tuple) else value


def _with_id(reply: Dict[str, Any], request: Optional[dict]) -> Dict[str, Any]:
    if request and isinstance(request.get("id"), int) and not isinstance(request.get("id"), bool):
        reply["id"] = request["id"]
    return reply


def _peek(data) -> Optional[dict]:
    """Best-effort read of a rejected frame's id, type and session, so its error still echoes them. The other
    values are skipped, not built, so peeking at an over-size message stays cheap."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        return None
    found: Dict[str, Any] = {}
    try:
        unpacker = msgpack.Unpacker(raw=False, strict_map_key=False, max_buffer_size=max(1, len(data)))
        unpacker.feed(data)
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            if key in ("id", "type", "session"):
                found[key] = unpacker.unpack()
            else:
                unpacker.skip()
    except Exception:  # an undecodable frame, not a map, or cut short: echo what was read
        pass
    return found or None


class BackgroundServer:
    """Runs a PolicyServer on its own event loop in a daemon thread: `with BackgroundServer(server) as bg:
    PolicyClient(bg.url)`. Port 0 picks a free port."""

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0, start_timeout: float = 30.0):
        self.server = server
        self.host = host
        self._port = port
        self._ready = threading.Event()
        self._error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, name="streamvln-serve", daemon=True)
        self._start_timeout = start_timeout

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.server.port}"

    def _run(self) -> None:
        try:
            asyncio.run(self.server.serve(self.host, self._port, lambda port: self._ready.set()))
        except BaseException as err:  # surfaced to the starting thread
            self._error = err
            self._ready.set()

    def __enter__(self) -> "BackgroundServer":
        self._thread.start()
        if not self._ready.wait(self._start_timeout) or self._error is not None:
            raise RuntimeError(f"policy server did not start: {self._error!r}")
        return self

    def __exit__(self, *exc_info) -> None:
        self.server.stop()
        self._thread.join(timeout=30)
