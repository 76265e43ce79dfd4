"""A policy server running the agent with voxel pruning: a session sending RGB-D and poses gets the actions of
the in-process agent fed the same (millimetre-quantised) depth, poses and intrinsics, and the server's state
holds the same pruned context."""

import numpy as np
import pytest

from streamvln_jax.agent import StreamingAgent
from streamvln_jax.client import PolicyClient, ServerError
from streamvln_jax.serve import observations
from streamvln_jax.serve.cli import load_agent
from streamvln_jax.serve.server import BackgroundServer, PolicyServer
from test_agent_pruning import INSTRUCTION, K, MEM, S, frame_for, geometry_for
from streamvln_jax.testing import ONE_LAYER, tiny_config, write_tiny_checkpoint

TURNS = 10  # the window start at turn 8 prunes its memory frames
# prefill_buckets=4 (the 7B default; configs/tiny.yaml has 1): pruned memory tokens get no cache slot
OVERRIDES = ["agent.pruning=memory", "agent.voxel_size=0.5", "agent.prune_threshold=0.25", "agent.prefill_buckets=4"]


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    checkpoint = write_tiny_checkpoint(str(tmp_path_factory.mktemp("ckpt")), tiny_config(*ONE_LAYER).model,
                                       never_stop=True)
    return load_agent(checkpoint, "configs/tiny.yaml", OVERRIDES, max_sessions=2)


def millimetres(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(depth_m * 1000.0), 0, 65535).astype(np.uint16)  # what the client sends


def in_process(agent):
    """Row 0 runs the episode, row 1 stays idle (zeros / identity, as the server fills idle rows)."""
    reference = StreamingAgent(agent.config, agent.params, agent.tokenizer, batch_size=agent.batch_size)
    state = reference.reset_row(reference.initial_state(), 0, INSTRUCTION)
    k = observations.session_intrinsics((S, S), K, None, S)
    rows = np.array([True, False])
    actions = []
    for turn in range(TURNS):
        depth, pose = geometry_for(turn)
        rgb = np.concatenate([frame_for(turn), np.zeros_like(frame_for(turn))])
        depths = np.stack([observations.prepare_depth(millimetres(depth), S), np.zeros((S, S), np.float32)])
        state, chosen = reference.act(state, rgb, depths, np.stack([pose, np.eye(4)]), np.stack([k, k]), rows=rows)
        actions.append([int(a) for a in chosen[0] if a >= 0])
    return actions, state


def test_pruning_server_equals_the_in_process_agent(agent):
    policy_server = PolicyServer(agent, "tiny", batch_window_ms=5.0)
    with BackgroundServer(policy_server) as background:
        with PolicyClient(background.url, timeout=120) as client:
            client.open(INSTRUCTION, image_size=(S, S), intrinsics=K)
            with pytest.raises(ServerError, match="pose"):  # this server needs geometry every step
                client.step(frame_for(0)[0], depth=geometry_for(0)[0])
            depth, pose = geometry_for(0)
            shear = np.eye(4)
            shear[0, 1] = 0.1
            for bad in (np.zeros((4, 4)), pose * 1000.0, pose @ shear):  # pruning would project with these
                with pytest.raises(ServerError, match="must be a rigid transform") as err:
                    client.step(frame_for(0)[0], depth=depth, pose=bad)
                assert err.value.field == "step.pose"
            got = []
            for turn in range(TURNS):
                depth, pose = geometry_for(turn)
                got.append(client.step(frame_for(turn)[0], depth=depth, pose=pose)["actions"])
            served = policy_server.state
            client.close()
    expected, state = in_process(agent)
    assert got == expected
    slots = np.asarray(served.context_slots[0])
    np.testing.assert_array_equal(slots, np.asarray(state.context_slots[0]))
    assert (slots[:MEM] < 0).any() and (slots[:MEM] >= 0).any()  # memory tokens pruned and kept
