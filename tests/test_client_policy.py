"""PolicyClient against a small in-test websocket server that speaks the protocol (the real server is elsewhere)."""

import importlib.util
import time

import numpy as np
import pytest

from streamvln_jax.client import protocol
from streamvln_jax.client.policy_client import PolicyClient, ServerError, ServerTimeout

from policy_servers import ProtocolServer


class FakeServer(ProtocolServer):
    """Turns left when the frame is dark, else goes forward. `silent` makes it drop step requests (to test the
    client's timeout), `drop` close the connection at a step."""

    def __init__(self):
        self.silent = False
        self.drop = False
        super().__init__()

    def withhold(self):
        return "silent" if self.silent else "drop" if self.drop else None

    def actions(self, state, request):
        rgb = protocol.decode_image(request["rgb"], "step.rgb", state["size"])
        if request.get("depth") is not None:
            protocol.decode_depth(request["depth"], "step.depth", state["size"])
        return [2] if rgb.mean() < 100 else [1, 1, 1, 1]


@pytest.fixture
def server():
    fake = FakeServer()
    yield fake
    fake.close()


def test_open_step_reset_close_info(server):
    with PolicyClient(server.url, timeout=5.0) as client:
        assert client.info()["model"] == "fake"
        session = client.open("walk to the red sofa", image_size=(48, 64), hfov=79.0, options={"prompt": "x"})
        dark = np.zeros((48, 64, 3), np.uint8)
        bright = np.full((48, 64, 3), 200, np.uint8)
        assert client.step(dark)["actions"] == [2]
        reply = client.step(bright, depth=np.full((48, 64), 2.5, np.float32), pose=np.eye(4))
        assert reply["actions"] == [1, 1, 1, 1] and reply["step"] == 1 and reply["timings"]["model_ms"] == 1.0
        client.reset("now go to the kitchen")
        assert client.step(bright)["step"] == 0
        client.close()
        assert client.session is None and session not in server.sessions
    opened = server.received[1]
    assert opened["hfov"] == 79.0 and opened["image_size"] == [48, 64] and opened["options"] == {"prompt": "x"}
    stepped = server.received[3]
    np.testing.assert_array_equal(protocol.decode_depth(stepped["depth"]), np.full((48, 64), 2500))
    assert [m["step"] for m in server.received if m["type"] == "step"] == [0, 1, 0]


def test_server_errors_raise_with_code_and_field(server):
    encoding = "raw" if importlib.util.find_spec("PIL") is None else "png"  # Pillow is optional ('[images]')
    with PolicyClient(server.url, timeout=5.0, rgb_encoding=encoding) as client:
        client.open("go", image_size=(8, 8), intrinsics=np.diag([5.0, 5.0, 1.0]))
        with pytest.raises(ServerError) as err:
            client.step(np.zeros((4, 4, 3), np.uint8))
        assert err.value.code == protocol.WRONG_IMAGE_SIZE and err.value.field == "step.rgb.shape"
        assert client.step(np.zeros((8, 8, 3), np.uint8))["actions"] == [2]  # the session still works
        server.sessions.clear()  # the server forgot the session (e.g. it timed out there)
        with pytest.raises(ServerError, match="unknown_session"):
            client.step(np.zeros((8, 8, 3), np.uint8))


def test_client_misuse_is_caught_locally(server):
    with PolicyClient(server.url, timeout=5.0) as client:
        with pytest.raises(RuntimeError, match="no open session"):
            client.step(np.zeros((8, 8, 3), np.uint8))
        client.open("go", image_size=(8, 8))
        with pytest.raises(RuntimeError, match="still open"):
            client.open("again", image_size=(8, 8))
        with pytest.raises(protocol.ProtocolError, match="rgb: must be uint8"):
            client.step(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="rgb_encoding"):
        PolicyClient(server.url, rgb_encoding="webp")


def test_timeout_when_replies_stop_and_late_replies_are_skipped(server):
    with PolicyClient(server.url, timeout=0.3) as client:
        client.open("go", image_size=(8, 8))
        server.silent = True
        start = time.perf_counter()
        with pytest.raises(ServerTimeout, match="no reply to step within 0.3 s"):
            client.step(np.zeros((8, 8, 3), np.uint8))
        assert time.perf_counter() - start < 2.0
        server.silent = False
        assert client.step(np.zeros((8, 8, 3), np.uint8))["actions"] == [2]


def test_dropped_connection_raises_connection_error(server):
    with PolicyClient(server.url, timeout=5.0) as client:
        client.open("go", image_size=(8, 8))
        server.drop = True
        with pytest.raises(ConnectionError, match="closed during step"):
            client.step(np.zeros((8, 8, 3), np.uint8))
