"""The websocket policy server (issue 8): many sessions share one batched `StreamingAgent` state.

Each connection's requests are checked and queued in arrival order on the event loop; frames are decoded and
resized in a small thread pool; ONE batcher task owns the agent state and runs every agent call in a single
model thread, so the event loop keeps answering while the model runs. Steps of different sessions that arrive
within the batching window become one `act` call with a rows mask (window 0: one call per message). Replies go
back in request order per connection. docs/protocol.md is the wire format.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import itertools
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Deque, Dict, List, Optional

import msgpack
import numpy as np

from streamvln_jax.client import protocol
from streamvln_jax.client.protocol import ProtocolError
from streamvln_jax.serve import observations
from streamvln_jax.serve.sessions import Session, SessionTable

log = logging.getLogger("streamvln_jax.serve")


@dataclasses.dataclass
class _Step:
    session: Session
    request_id: Optional[int]
    step: int
    rgb: np.ndarray  # uint8 [S, S, 3]
    depth: Optional[np.ndarray]  # float32 metres [S, S]
    pose: Optional[np.ndarray]  # float64 [4, 4]
    received: float
    queued: float
    reply: asyncio.Future


@dataclasses.dataclass
class _Control:
    """An agent-state change (open / reset) run in order with the steps."""

    run: Callable[[], Dict[str, Any]]  # runs in the model thread; returns the reply
    reply: asyncio.Future
    session: Optional[Session] = None


class PolicyServer:
    """`PolicyServer(agent, model_name)`; `await server.serve(host, port)` runs until `stop()`."""

    def __init__(self, agent, model_name: str = "streamvln", batch_window_ms: float = 5.0,
                 idle_timeout_s: float = 300.0, prep_threads: int = 2):
        if batch_window_ms < 0 or idle_timeout_s <= 0:
            raise ValueError("batch_window_ms must be >= 0 and idle_timeout_s > 0")
        self.agent = agent
        self.model_name = model_name
        self.size = agent.config.model.vision.image_size
        self.pruning = agent.config.agent.pruning  # != "none": depth and pose are needed every step
        self.batch_window_s = batch_window_ms / 1000.0
        self.idle_timeout_s = idle_timeout_s
        self.sessions = SessionTable(agent.batch_size)
        self.state = agent.initial_state()
        self.stats = {"batches": 0, "steps": 0, "rows_per_batch_max": 0}
        self._model_pool = ThreadPoolExecutor(1, thread_name_prefix="streamvln-model")
        self._prep_pool = ThreadPoolExecutor(max(1, prep_threads), thread_name_prefix="streamvln-prep")
        self._pending: Deque[Any] = collections.deque()
        self._connections = itertools.count(1)
        self._arrived: Optional[asyncio.Event] = None
        self._stopped: Optional[asyncio.Event] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self.port: Optional[int] = None

    # ------------------------------------------------------------------------------------------ lifecycle

    async def serve(self, host: str = "127.0.0.1", port: int = 8000,
                    started: Optional[Callable[[int], None]] = None) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._arrived, self._stopped = asyncio.Event(), asyncio.Event()
        workers = [asyncio.create_task(self._batcher()), asyncio.create_task(self._reaper())]
        try:
            # REFERENCE-free: the protocol's frame limit (a raw 640x480 RGB-D frame is > websockets' 1 MiB).
            async with serve(self._handle, host, port, max_size=protocol.MAX_MESSAGE_BYTES,
                             compression=None) as server:
                self.port = server.sockets[0].getsockname()[1]
                if started is not None:
                    started(self.port)
                await self._stopped.wait()
        finally:
            for task in workers:
                task.cancel()
            await asyncio.gather(*workers, return_exceptions=True)
            self._model_pool.shutdown(wait=True)
            self._prep_pool.shutdown(wait=True)

    def stop(self) -> None:
        """Thread-safe: ends `serve`."""
        if self._loop is not None and self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)

    # ------------------------------------------------------------------------------------------ connections

    async def _handle(self, connection) -> None:
        from websockets.exceptions import ConnectionClosed

        conn = next(self._connections)
        replies: asyncio.Queue = asyncio.Queue()
        sender = asyncio.create_task(self._send_replies(connection, replies))
        try:
            async for data in connection:
                replies.put_nowait(await self._accept(conn, data))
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
        instruction = message["instruction"]
        session = self.sessions.open(conn, image_size, intrinsics, instruction)
        reply = {"type": "open_reply", "session": session.id, "image_size": list(image_size), "options": options,
                 "protocol_version": protocol.PROTOCOL_VERSION}
        return self._control(session, lambda: self._reset_row(session, instruction, "open", reply), message)

    async def _on_reset(self, conn: int, message: dict, received: float) -> asyncio.Future:
        session = self.sessions.get(message["session"], conn, "reset.session")
        session.touch()
        session.next_step = 0
        session.episode += 1
        reply = {"type": "reset_reply", "session": session.id, "episode": session.episode}
        return self._control(session, lambda: self._reset_row(session, message["instruction"], "reset", reply),
                             message)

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
        session.pending += 1
        try:
            rgb, depth, pose = await self._loop.run_in_executor(self._prep_pool, self._prepare, session, message)
        finally:
            session.pending -= 1
        if session.closed:
            raise ProtocolError(f"session {session.id} was closed while its frame was decoded", "step.session",
                                protocol.SESSION_CLOSED)
        item = _Step(session, message.get("id"), session.next_step, rgb, depth, pose, received,
                     time.perf_counter(), self._loop.create_future())
        session.next_step += 1
        session.pending += 1
        self._queue(item)
        return item.reply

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

    # ------------------------------------------------------------------------------------------ the agent

    def _control(self, session: Session, run: Callable[[], Dict[str, Any]], message: dict) -> asyncio.Future:
        item = _Control(lambda: _with_id(run(), message), self._loop.create_future(), session)
        session.pending += 1
        self._queue(item)
        return item.reply

    def _reset_row(self, session: Session, instruction: str, request: str, reply: dict) -> Dict[str, Any]:
        """Model thread: a new episode in the session's row (seeded from the instruction, as in-process)."""
        try:
            self.state = self.agent.reset_row(self.state, session.row, instruction)
        except ValueError as err:
            if request == "open":
                self._loop.call_soon_threadsafe(self.sessions.close, session, "closed")
            return protocol.error_message(protocol.BAD_FIELD, str(err), f"{request}.instruction", request,
                                          session=session.id)
        session.stopped_at = None
        session.instruction = instruction
        return reply

    def _queue(self, item) -> None:
        self._pending.append(item)
        self._arrived.set()

    async def _next_item(self, deadline: Optional[float]):
        """The oldest queued item, waiting until `deadline` (loop time; None: forever). None on timeout."""
        while not self._pending:
            self._arrived.clear()
            timeout = None if deadline is None else deadline - self._loop.time()
            if timeout is not None and timeout <= 0:
                return None
            try:
                await asyncio.wait_for(self._arrived.wait(), timeout)
            except asyncio.TimeoutError:
                return None
        return self._pending.popleft()

    async def _batcher(self) -> None:
        while True:
            item = await self._next_item(None)
            if isinstance(item, _Control):
                await self._run_control(item)
                continue
            batch = [item]
            if self.batch_window_s > 0:
                await self._gather(batch)
            await self._run_batch(batch)

    async def _gather(self, batch: List[_Step]) -> None:
        """Adds steps of other sessions until the window closes or every open session has a step in. The
        first item that cannot join (a control, a second step of a row) stays first in the queue."""
        deadline = self._loop.time() + self.batch_window_s
        rows = {batch[0].session.row}
        while len(batch) < self.sessions.in_use:
            item = await self._next_item(deadline)
            if item is None:
                return
            if not isinstance(item, _Step) or item.session.row in rows:
                self._pending.appendleft(item)
                return
            batch.append(item)
            rows.add(item.session.row)

    async def _run_control(self, item: _Control) -> None:
        try:
            reply = await self._loop.run_in_executor(self._model_pool, item.run)
        except Exception as err:
            log.exception("agent reset failed")
            reply = protocol.error_message(protocol.INTERNAL, f"{type(err).__name__}: {err}")
        finally:
            if item.session is not None:
                item.session.pending -= 1
        item.reply.set_result(reply)

    async def _run_batch(self, batch: List[_Step]) -> None:
        for item in batch:
            item.session.pending -= 1
        live = []
        for item in batch:
            error = self._stale(item)
            if error is not None:
                item.reply.set_result(error)
            else:
                live.append(item)
        if not live:
            return
        started = time.perf_counter()
        try:
            actions, model_s = await self._loop.run_in_executor(self._model_pool, self._act, live)
        except Exception as err:
            log.exception("agent step failed")
            for item in live:
                item.reply.set_result(_step_error(item, protocol.INTERNAL, f"{type(err).__name__}: {err}", None))
            return
        self.stats["batches"] += 1
        self.stats["steps"] += len(live)
        self.stats["rows_per_batch_max"] = max(self.stats["rows_per_batch_max"], len(live))
        for item in live:
            chosen = [int(a) for a in actions[item.session.row] if a >= 0]
            if 0 in chosen:
                item.session.stopped_at = item.step
            item.session.touch()
            timings = {"queue_ms": (started - item.queued) * 1e3, "model_ms": model_s * 1e3,
                       "prep_ms": (item.queued - item.received) * 1e3,
                       "server_ms": (time.perf_counter() - item.received) * 1e3, "batch_size": float(len(live))}
            item.reply.set_result(_with_id({"type": "step_reply", "session": item.session.id, "actions": chosen,
                                            "step": item.step, "timings": timings}, {"id": item.request_id}))

    def _stale(self, item: _Step) -> Optional[Dict[str, Any]]:
        session = item.session
        if session.closed:
            return _step_error(item, protocol.SESSION_CLOSED, f"session {session.id} was closed", "step.session")
        if session.stopped_at is not None:
            return _step_error(item, protocol.OUT_OF_ORDER, f"the episode ended with STOP at step "
                               f"{session.stopped_at}; send reset (a new instruction) or close", "step")
        return None

    def _act(self, live: List[_Step]):
        """Model thread: one batched turn for the rows in `live`; the other rows keep their state."""
        b, s = self.agent.batch_size, self.size
        rgb = np.zeros((b, s, s, 3), np.uint8)
        rows = np.zeros((b,), bool)
        intrinsics = np.tile(observations.session_intrinsics((s, s), None, None, s), (b, 1, 1))
        geometry = self.pruning != "none"  # then every row needs all three (idle rows: zeros / identity)
        depth = np.zeros((b, s, s), np.float32) if geometry or any(i.depth is not None for i in live) else None
        pose = np.tile(np.eye(4), (b, 1, 1)) if geometry or any(i.pose is not None for i in live) else None
        for item in live:
            row = item.session.row
            rows[row] = True
            rgb[row] = item.rgb
            intrinsics[row] = item.session.intrinsics
            if item.depth is not None:
                depth[row] = item.depth
            if item.pose is not None:
                pose[row] = item.pose
        started = time.perf_counter()
        self.state, actions = self.agent.act(self.state, rgb, depth=depth, pose=pose, intrinsics=intrinsics,
                                             rows=rows)
        return np.asarray(actions), time.perf_counter() - started

    async def _reaper(self) -> None:
        """Closes sessions idle for longer than the timeout (their later requests get unknown_session)."""
        period = min(1.0, self.idle_timeout_s / 4)
        while True:
            await asyncio.sleep(period)
            for session in self.sessions.idle(self.idle_timeout_s):
                log.info("session %s timed out", session.id)
                self.sessions.close(session, f"timed out after {self.idle_timeout_s:g} s idle")


def _normalised(value):
    return list(value) if isinstance(value, tuple) else value


def _with_id(reply: Dict[str, Any], request: Optional[dict]) -> Dict[str, Any]:
    if request and isinstance(request.get("id"), int) and not isinstance(request.get("id"), bool):
        reply["id"] = request["id"]
    return reply


def _step_error(item: _Step, code: str, message: str, field: Optional[str]) -> Dict[str, Any]:
    return protocol.error_message(code, message, field, "step", item.request_id, item.session.id)


def _peek(data) -> Optional[dict]:
    """Best-effort read of a rejected frame, so its error still echoes the id, type and session."""
    try:
        message = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)
    except Exception:  # any undecodable frame: nothing to echo
        return None
    return message if isinstance(message, dict) else None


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
