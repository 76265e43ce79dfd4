"""The policy server's batcher and model thread: the only code that touches the shared agent state.

Requests arrive from the connection handlers (serve/server.py) already checked, decoded and admitted (the
server bounds what each session and all sessions may have queued), as `Step`s (one frame of one session) and
`Control`s (open / reset: a new episode in a session's row). Each session has its own queue, run in arrival
order. A batch takes the first step of every session's queue (round robin: one step per session, so a session
with many queued steps delays nobody else by more than one turn), waiting up to the batching window for the
sessions without one; it becomes one `agent.act` call with a rows mask (window 0: no waiting). A queued control
runs before the batch. Every agent call runs in ONE model thread, so the event loop keeps answering while the
model runs.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Deque, Dict, List, Optional, Union

import numpy as np

from streamvln_jax.client import protocol
from streamvln_jax.serve import observations
from streamvln_jax.serve.sessions import Session, SessionTable

log = logging.getLogger("streamvln_jax.serve")


@dataclasses.dataclass
class Step:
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
class Control:
    """An agent-state change (open / reset) run in order with the steps."""

    run: Callable[[], Dict[str, Any]]  # runs in the model thread; returns the reply
    reply: asyncio.Future
    session: Session
    request: str  # "open" or "reset"
    request_id: Optional[int]


class Batcher:
    """Owns the batched agent state. `start()` (on the server's event loop) runs it until the task is cancelled;
    `step` and `reset` queue work and return the future of its reply; `shutdown()` ends the model thread."""

    def __init__(self, agent, sessions: SessionTable, batch_window_s: float):
        self.agent = agent
        self.sessions = sessions
        self.batch_window_s = batch_window_s
        self.size = agent.config.model.vision.image_size
        self.pruning = agent.config.agent.pruning  # != "none": depth and pose are needed every step
        self.state = agent.initial_state()
        self.stats = {"batches": 0, "steps": 0, "rows_per_batch_max": 0}
        self._model_pool = ThreadPoolExecutor(1, thread_name_prefix="streamvln-model")
        self._queues: Dict[str, Deque[Union[Step, Control]]] = {}  # session id -> its queued items, oldest first
        self._arrived: Optional[asyncio.Event] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None

    # ------------------------------------------------------------------------------------------ interface

    def start(self) -> asyncio.Task:
        self._loop = asyncio.get_running_loop()
        self._arrived = asyncio.Event()
        return asyncio.create_task(self._run())

    def shutdown(self) -> None:
        self._model_pool.shutdown(wait=True)

    def warm_up(self) -> None:
        """Compiles every executable serving runs, with the arguments serving passes (a one-row reset, a full
        reset, one turn with the rows mask and this server's geometry inputs), then starts again from a fresh
        state: afterwards serving compiles nothing. Call it before the port opens."""
        b, s = self.agent.batch_size, self.size
        state = self.agent.reset_row(self.state, 0, "warm up")
        session = Session(id="warm-up", row=0, connection=0, image_size=(s, s), instruction="warm up",
                          intrinsics=observations.session_intrinsics((s, s), None, None, s), last_active=0.0)
        geometry = self.pruning != "none"
        frame = Step(session, None, 0, np.zeros((s, s, 3), np.uint8), np.ones((s, s), np.float32) if geometry
                     else None, np.eye(4) if geometry else None, 0.0, 0.0, None)
        rgb, depth, pose, intrinsics, rows = self.batch_inputs([frame])
        state, _ = self.agent.act(state, rgb, depth=depth, pose=pose, intrinsics=intrinsics, rows=rows)
        del state  # donated to nothing further: the full reset below starts from a fresh state
        self.agent.reset(["warm up"] * b)
        self.state = self.agent.initial_state()

    def step(self, session: Session, request_id: Optional[int], rgb: np.ndarray, depth: Optional[np.ndarray],
             pose: Optional[np.ndarray], received: float) -> asyncio.Future:
        """Queues the session's next frame (its step counter advances now, so order errors are immediate)."""
        item = Step(session, request_id, session.next_step, rgb, depth, pose, received, time.perf_counter(),
                    self._loop.create_future())
        session.next_step += 1
        self._queue(item)
        return item.reply

    def reset(self, session: Session, instruction: str, request: str, reply: Dict[str, Any]) -> asyncio.Future:
        """Queues a new episode in the session's row; the future gives `reply`, or an error naming
        `<request>.instruction` when the agent refuses the instruction (`request` is "open" or "reset")."""
        request_id = reply.get("id")
        item = Control(lambda: self._reset_row(session, instruction, request, request_id, reply),
                       self._loop.create_future(), session, request, request_id)
        self._queue(item)
        return item.reply

    # ------------------------------------------------------------------------------------------ the queues

    def _queue(self, item: Union[Step, Control], first: bool = False) -> None:
        queue = self._queues.setdefault(item.session.id, collections.deque())
        if first:
            queue.appendleft(item)
        else:
            queue.append(item)
        self._arrived.set()

    def _heads(self, kind: type, taken: Optional[set] = None) -> List[Any]:
        """Pops the first item of every session's queue (but `taken`'s) where that item is a `kind`."""
        heads = []
        for session_id, queue in list(self._queues.items()):
            if isinstance(queue[0], kind) and (taken is None or session_id not in taken):
                heads.append(queue.popleft())
                if not queue:
                    del self._queues[session_id]
        return heads

    async def _arrival(self, deadline: Optional[float]) -> bool:
        """Waits for the next queued item until `deadline` (loop time; None: forever); False on timeout."""
        self._arrived.clear()
        timeout = None if deadline is None else deadline - self._loop.time()
        if timeout is not None and timeout <= 0:
            return False
        try:
            await asyncio.wait_for(self._arrived.wait(), timeout)
        except asyncio.TimeoutError:
            return False
        return True

    async def _run(self) -> None:
        while True:
            if not self._queues:
                await self._arrival(None)
                continue
            for control in self._heads(Control):
                await self._run_control(control)
            batch = self._heads(Step)
            if batch and self.batch_window_s > 0:
                await self._gather(batch)
            if batch:
                await self._run_batch(batch)

    async def _gather(self, batch: List[Step]) -> None:
        """Adds the first step of the other sessions' queues until the window closes or every open session has
        a step in."""
        deadline = self._loop.time() + self.batch_window_s
        taken = {item.session.id for item in batch}
        while len(batch) < self.sessions.in_use and await self._arrival(deadline):
            for item in self._heads(Step, taken):
                batch.append(item)
                taken.add(item.session.id)

    # ------------------------------------------------------------------------------------------ running items

    async def _run_control(self, item: Control) -> None:
        if item.session.closed:  # its row may already hold another session: leave it alone
            item.reply.set_result(protocol.error_message(
                protocol.SESSION_CLOSED, f"session {item.session.id} was closed", f"{item.request}.session",
                item.request, item.request_id, item.session.id))
            return
        try:
            reply = await self._loop.run_in_executor(self._model_pool, item.run)
        except Exception as err:
            log.exception("agent reset failed")
            reply = protocol.error_message(protocol.INTERNAL, f"{type(err).__name__}: {err}", None, item.request,
                                           item.request_id, item.session.id)
        item.reply.set_result(reply)

    async def _run_batch(self, batch: List[Step]) -> None:
        live = []
        for item in batch:
            error = _stale(item)
            if error is not None:
                item.reply.set_result(error)
            else:
                live.append(item)
        if not live:
            return
        started = time.perf_counter()
        try:
            actions, waiting, model_s = await self._loop.run_in_executor(self._model_pool, self._act, live)
        except Exception as err:
            log.exception("agent step failed")
            for item in live:
                item.reply.set_result(step_error(item, protocol.INTERNAL, f"{type(err).__name__}: {err}", None))
            return
        self.stats["batches"] += 1
        self.stats["steps"] += len(live)
        self.stats["rows_per_batch_max"] = max(self.stats["rows_per_batch_max"], len(live))
        # A window start beyond the agent's lanes (agent.start_lanes) waited: its state is untouched, so the same
        # step runs again first in the next batch and its reply comes a turn later.
        for item in (item for item in live if waiting[item.session.row]):
            self._queue(item, first=True)
            self.stats["waits"] = self.stats.get("waits", 0) + 1
        for item in (item for item in live if not waiting[item.session.row]):
            chosen = [int(a) for a in actions[item.session.row] if a >= 0]
            if 0 in chosen:
                item.session.stopped_at = item.step
            item.session.touch()
            timings = {"queue_ms": (started - item.queued) * 1e3, "model_ms": model_s * 1e3,
                       "prep_ms": (item.queued - item.received) * 1e3,
                       "server_ms": (time.perf_counter() - item.received) * 1e3, "batch_size": float(len(live))}
            reply = {"type": "step_reply", "session": item.session.id, "actions": chosen, "step": item.step,
                     "timings": timings}
            if item.request_id is not None:
                reply["id"] = item.request_id
            item.reply.set_result(reply)

    # ------------------------------------------------------------------------------------------ model thread

    def _reset_row(self, session: Session, instruction: str, request: str, request_id: Optional[int],
                   reply: dict) -> Dict[str, Any]:
        """A new episode in the session's row (seeded from the instruction, as in-process)."""
        try:
            instruction, truncated = self.agent.fit_instruction(instruction)  # cut, never refused, when too long
            self.state = self.agent.reset_row(self.state, session.row, instruction)
            reply["instruction_truncated"] = truncated
        except ValueError as err:
            if request == "open":
                self._loop.call_soon_threadsafe(self.sessions.close, session, "closed")
            return protocol.error_message(protocol.BAD_FIELD, str(err), f"{request}.instruction", request,
                                          request_id, session.id)
        session.stopped_at = None
        session.instruction = instruction
        return reply

    def _act(self, live: List[Step]):
        """One batched turn for the rows in `live`; the other rows keep their state."""
        rgb, depth, pose, intrinsics, rows = self.batch_inputs(live)
        started = time.perf_counter()
        turn = self.agent.turn(self.state, rgb, depth=depth, pose=pose, intrinsics=intrinsics, rows=rows)
        self.state = turn.state
        return turn.actions, np.asarray(turn.waiting), time.perf_counter() - started

    def batch_inputs(self, live: List[Step]):
        """(rgb, depth, pose, intrinsics, rows) of one `agent.act` call: the live rows' frames, zeros elsewhere.
        Depth and pose are passed only when pruning needs them (then every row has them: idle rows zeros /
        identity); otherwise the agent ignores them, so leaving them out keeps one executable."""
        b, s = self.agent.batch_size, self.size
        rgb = np.zeros((b, s, s, 3), np.uint8)
        rows = np.zeros((b,), bool)
        intrinsics = np.tile(observations.session_intrinsics((s, s), None, None, s), (b, 1, 1))
        geometry = self.pruning != "none"
        depth = np.zeros((b, s, s), np.float32) if geometry else None
        pose = np.tile(np.eye(4), (b, 1, 1)) if geometry else None
        for item in live:
            row = item.session.row
            rows[row] = True
            rgb[row] = item.rgb
            intrinsics[row] = item.session.intrinsics
            if geometry:
                depth[row] = item.depth
                pose[row] = item.pose
        return rgb, depth, pose, intrinsics, rows


def _stale(item: Step) -> Optional[Dict[str, Any]]:
    session = item.session
    if session.closed:
        return step_error(item, protocol.SESSION_CLOSED, f"session {session.id} was closed", "step.session")
    if session.stopped_at is not None:
        return step_error(item, protocol.OUT_OF_ORDER, f"the episode ended with STOP at step "
                          f"{session.stopped_at}; send reset (a new instruction) or close", "step")
    return None


def step_error(item: Step, code: str, message: str, field: Optional[str]) -> Dict[str, Any]:
    return protocol.error_message(code, message, field, "step", item.request_id, item.session.id)
