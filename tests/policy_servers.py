"""In-test websocket servers that speak the policy protocol (streamvln_jax.client.protocol), for the client and
the Habitat worker tests (JAX-free, Python 3.9; the real server is tests/test_serve.py's)."""

from __future__ import annotations

import threading
import time
from typing import Optional

from websockets.sync.server import serve

from streamvln_jax.client import protocol


class StepFailed(Exception):
    """Raised by a server's `actions` to answer the step with the protocol's internal error."""


class ProtocolServer:
    """Answers open / info / reset / close by the protocol, and a step with `actions(state, request)` (a
    subclass's policy, which may raise StepFailed); a malformed request gets the protocol's error reply. `withhold()` may keep a step's reply
    back ("silent") or drop the connection instead ("drop")."""

    model = "fake"
    max_sessions = 4

    def __init__(self, delay: float = 0.0):
        self.delay = delay  # seconds before each step reply
        self.sessions = {}
        self.received = []
        self._opened = 0
        self._server = serve(self._handle, "127.0.0.1", 0, max_size=protocol.MAX_MESSAGE_BYTES, compression=None)
        self.url = f"ws://127.0.0.1:{self._server.socket.getsockname()[1]}"
        threading.Thread(target=self._server.serve_forever, daemon=True).start()

    def close(self):
        self._server.shutdown()

    def withhold(self) -> Optional[str]:
        return None

    def actions(self, state: dict, request: dict) -> list:
        """The actions of one step reply: each test's server subclass scripts them."""
        raise NotImplementedError(f"{type(self).__name__} does not script its actions")

    def _handle(self, connection):
        for data in connection:
            request = None
            try:
                request = protocol.decode_message(data)
                self.received.append(request)
                withheld = self.withhold() if request["type"] == "step" else None
                if withheld == "silent":
                    continue
                if withheld == "drop":
                    connection.close()
                    return
                reply = self._answer(request)
            except protocol.ProtocolError as err:
                reply = protocol.error_from_exception(err, request)
            connection.send(protocol.encode_message(reply))

    def _answer(self, request):
        kind, rid = request["type"], request.get("id")
        if kind == "open":
            session = f"s{self._opened}"
            self._opened += 1
            self.sessions[session] = {"size": request["image_size"], "instruction": request["instruction"],
                                      "steps": 0}
            return {"type": "open_reply", "id": rid, "session": session, "image_size": request["image_size"]}
        if kind == "info":
            return {"type": "info_reply", "id": rid, "model": self.model, "sessions_in_use": len(self.sessions),
                    "max_sessions": self.max_sessions}
        state = self.sessions.get(request["session"])
        if state is None:
            return protocol.error_message(protocol.UNKNOWN_SESSION, f"no session {request['session']!r}",
                                          f"{kind}.session", kind, rid)
        if kind == "reset":
            state.update(instruction=request["instruction"], steps=0)
            return {"type": "reset_reply", "id": rid, "session": request["session"], "episode": 1}
        if kind == "close":
            del self.sessions[request["session"]]
            return {"type": "close_reply", "id": rid, "session": request["session"]}
        time.sleep(self.delay)
        try:
            actions = self.actions(state, request)
        except StepFailed as err:
            return protocol.error_message(protocol.INTERNAL, str(err), None, "step", rid)
        state["steps"] += 1
        return {"type": "step_reply", "id": rid, "session": request["session"], "actions": actions,
                "step": state["steps"] - 1, "timings": {"queue_ms": 0.0, "model_ms": 1.0, "server_ms": 1.0}}
