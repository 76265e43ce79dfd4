"""The policy server with window-start lanes (agent.start_lanes=[1]): three sessions that start their episodes in
the same batch get one window start per turn, the others' steps are replayed in the next batch (replies a turn
later), and every session gets exactly the actions of the in-process agent without lanes."""

import dataclasses
import threading

import numpy as np

from streamvln_jax.agent import StreamingAgent
from streamvln_jax.client import PolicyClient
from streamvln_jax.serve.cli import load_agent
from streamvln_jax.serve.server import BackgroundServer, PolicyServer
from test_serve import IMAGE_SIZE, INSTRUCTIONS, SERVED_MODEL, frame, in_process_actions
from streamvln_jax.testing import write_tiny_checkpoint

SESSIONS, TURNS = 3, 10  # 10 turns: the window start at turn 8 too


def test_lanes_replay_waiting_steps_and_keep_the_actions(tmp_path):
    checkpoint = write_tiny_checkpoint(str(tmp_path / "ckpt"), SERVED_MODEL, never_stop=True)
    agent = load_agent(checkpoint, "configs/tiny.yaml", ["agent.start_lanes=[1]"], 4)
    plain = StreamingAgent(dataclasses.replace(agent.config, agent=dataclasses.replace(agent.config.agent,
                                                                                         start_lanes=())),
                           agent.params, agent.tokenizer, batch_size=agent.batch_size)
    expected = in_process_actions(plain, INSTRUCTIONS[:SESSIONS], TURNS)
    opened = threading.Barrier(SESSIONS)
    results = [None] * SESSIONS

    def session(index, url):
        try:
            with PolicyClient(url, timeout=120) as client:
                client.open(INSTRUCTIONS[index], image_size=IMAGE_SIZE, hfov=79.0)
                opened.wait(timeout=60)  # every session's first step (a window start) can join one batch
                results[index] = [client.step(frame(index, t))["actions"] for t in range(TURNS)]
        except Exception as err:  # reported below
            results[index] = err

    with BackgroundServer(PolicyServer(agent, "tiny", batch_window_ms=200.0)) as background:
        threads = [threading.Thread(target=session, args=(i, background.url)) for i in range(SESSIONS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        stats = dict(background.server.batcher.stats)
    for index, got in enumerate(results):
        assert not isinstance(got, Exception), got
        assert got == expected[index], f"session {index}"
    assert stats.get("waits", 0) >= 1  # some window start waited for a lane
    assert np.all([len(a) == 4 for r in results for a in r])
