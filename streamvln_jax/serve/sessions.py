"""Sessions of the policy server: each holds one row of the shared batched agent state (plain
bookkeeping: ids, rows, per-session camera, step counters, idle times)."""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import secrets
import time
from typing import Dict, List, Optional, Tuple

import numpy as np

from streamvln_jax.client import protocol
from streamvln_jax.client.protocol import ProtocolError

RECENTLY_CLOSED = 4096  # closed ids remembered, so a late request gets session_closed instead of unknown_session


@dataclasses.dataclass
class Session:
    id: str
    row: int
    connection: int
    image_size: Tuple[int, int]
    intrinsics: np.ndarray  # 3x3 at the model's S x S
    instruction: str
    last_active: float
    episode: int = 0
    next_step: int = 0  # the `step` counter expected next (checked when a step is queued)
    stopped_at: Optional[int] = None  # the step whose reply held STOP; later steps are out of order until reset
    closed: bool = False
    pending: int = 0  # queued requests not yet answered (an idle timeout never hits these)
    answered: asyncio.Event = dataclasses.field(default_factory=asyncio.Event, repr=False)  # set as one is

    def touch(self) -> None:
        self.last_active = time.monotonic()


class SessionTable:
    """Maps session ids to rows 0..B-1; a closed session's row is reused by the next `open`."""

    def __init__(self, max_sessions: int):
        self.max_sessions = max_sessions
        self._free_rows: List[int] = list(range(max_sessions))
        self._sessions: Dict[str, Session] = {}
        self._closed: "collections.OrderedDict[str, str]" = collections.OrderedDict()  # id -> why

    @property
    def in_use(self) -> int:
        return len(self._sessions)

    def open(self, connection: int, image_size, intrinsics: np.ndarray, instruction: str) -> Session:
        if not self._free_rows:
            raise ProtocolError(f"all {self.max_sessions} sessions are in use; close one or start the server "
                                "with a larger --max-sessions", "open", protocol.NO_FREE_SESSION)
        self._free_rows.sort()
        session = Session(id=secrets.token_hex(8), row=self._free_rows.pop(0), connection=connection,
                          image_size=(int(image_size[0]), int(image_size[1])), intrinsics=intrinsics,
                          instruction=instruction, last_active=time.monotonic())
        self._sessions[session.id] = session
        return session

    def get(self, session_id: str, connection: int, field: str) -> Session:
        """The open session `session_id` of this connection, or ProtocolError (unknown / closed)."""
        session = self._sessions.get(session_id)
        if session is None or session.connection != connection:
            why = self._closed.get(session_id)
            if why is not None and session is None:
                code = protocol.SESSION_CLOSED if why == "closed" else protocol.UNKNOWN_SESSION
                raise ProtocolError(f"session {session_id} was {why}", field, code)
            raise ProtocolError(f"no open session {session_id!r} on this connection", field,
                                protocol.UNKNOWN_SESSION)
        return session

    def close(self, session: Session, why: str = "closed") -> None:
        """Frees the row; `why` ("closed", "dropped with its connection", "timed out ...") is kept for errors."""
        if session.closed:
            return
        session.closed = True
        del self._sessions[session.id]
        self._free_rows.append(session.row)
        self._closed[session.id] = why
        while len(self._closed) > RECENTLY_CLOSED:
            self._closed.popitem(last=False)

    def of_connection(self, connection: int) -> List[Session]:
        return [s for s in self._sessions.values() if s.connection == connection]

    def idle(self, timeout_s: float) -> List[Session]:
        now = time.monotonic()
        return [s for s in self._sessions.values() if not s.pending and now - s.last_active > timeout_s]

    def open_sessions(self) -> List[Session]:
        return list(self._sessions.values())
