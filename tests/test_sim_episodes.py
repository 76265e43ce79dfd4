"""GridWorld-CE episodes: generated files load back, the oracle succeeds, batched rollouts equal single ones."""


import jax
import numpy as np
import pytest

from streamvln_jax.vlnce.episodes import load_episodes
from streamvln_jax.sim import core, oracle
from streamvln_jax.sim.episodes_gen import instruction_corpus, make_dataset, word_list
from streamvln_jax.sim.gridenv import GridEnv
from streamvln_jax.sim.scene import load_scene, stack_scenes


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("gridworld")
    summary = make_dataset(str(out), num_scenes=5, episodes_per_scene=12, seed=7, val_fraction=0.2, progress=False)
    return out, summary


def test_generated_files_load_back(dataset):
    out, summary = dataset
    train = load_episodes(str(out / "episodes/train/train.json.gz"))
    val = load_episodes(str(out / "episodes/val_unseen/val_unseen.json.gz"))
    rxr = load_episodes(str(out / "episodes/val_unseen/val_unseen_{role}.json.gz"), roles=["guide"])
    assert len(train) == summary["train"] == 48 and len(val) == 12 and len(rxr) == 12
    assert not {e.scene_id for e in train} & {e.scene_id for e in val}
    words = set(instruction_corpus())
    for e in train + val:
        assert 5.0 <= e.geodesic_distance <= 20.0
        assert e.gt_locations and e.gt_actions[-1] == 0 and e.scene_id.startswith("gridworld/")
        assert np.allclose(e.reference_path[0], e.start_position) and np.allclose(e.reference_path[-1], e.goal_position)
        spacing = np.linalg.norm(np.diff(np.asarray(e.reference_path), axis=0), axis=1)
        assert spacing.max() < 2.6
        assert set(e.instruction.lower().replace(",", " ").replace(".", " ").split()) <= words
        assert e.instruction_tokens and max(e.instruction_tokens) < len(word_list())
        assert np.linalg.norm(np.asarray(e.start_position)[[0, 2]] - np.asarray(e.goal_position)[[0, 2]]) < 0.97 * e.geodesic_distance
    assert rxr[0].role == "guide" and rxr[0].language == "en-US"
    scene = load_scene(out / "scenes" / train[0].scene_id)
    assert scene.height.shape[0] >= 192


def test_oracle_success_and_spl(dataset):
    """docs/streamvln_facts.md, "Metrics": success = STOP within 3 m (strict), SPL = S * L* / max(L*, P)."""
    _, summary = dataset
    assert summary["oracle_success"] >= 0.98
    assert summary["oracle_spl"] >= 0.9


def test_waypoint_oracle_follows_reference_path(dataset):
    out, _ = dataset
    episodes = load_episodes(str(out / "episodes/val_unseen/val_unseen.json.gz"))[:3]
    params = core.EnvParams(render=False)
    run = jax.jit(lambda s, e: oracle.rollout_oracle(params, s, e, mode="waypoint"))
    for ep in episodes:
        scene = load_scene(out / "scenes" / ep.scene_id)
        arrays = core.episode_arrays(scene, ep, waypoint_fields=True)
        actions, positions, done, dist = map(np.asarray, run(core.to_device(scene), core.to_device(arrays)))
        n = int(np.argmax(done)) + 1
        assert done.any() and actions[n - 1] == 0 and dist[n] < 0.5
        # it passes within 0.6 m of every reference viewpoint, in order
        hits = [int(np.argmin(np.linalg.norm(positions[: n + 1] - p, axis=1))) for p in np.asarray(ep.reference_path)[1:]]
        for p, k in zip(np.asarray(ep.reference_path)[1:], hits):
            assert np.linalg.norm(positions[k] - p) < 0.6
        assert hits == sorted(hits)


def test_vmap_scan_matches_stepping_one_by_one(dataset):
    """8 episodes x 200 steps under jit(vmap(scan)) give the same trajectories as single-episode steps."""
    out, _ = dataset
    episodes = load_episodes(str(out / "episodes/train/train.json.gz"))[::6][:8]
    scenes = {e.scene_id: load_scene(out / "scenes" / e.scene_id) for e in episodes}
    params = core.EnvParams(render=False)
    arrays = [core.episode_arrays(scenes[e.scene_id], e) for e in episodes]
    scene_batch = stack_scenes([scenes[e.scene_id] for e in episodes])
    episode_batch = jax.tree.map(lambda *x: np.stack(x), *arrays)
    rng = np.random.default_rng(0)
    actions = rng.choice(4, size=(8, 200), p=[0.01, 0.6, 0.2, 0.19]).astype(np.int32)

    def rollout(scene, episode, acts):
        state, _ = core.reset(params, scene, episode)

        def body(state, a):
            state, _, info = core.step(params, scene, episode, state, a)
            return state, (info["position"], info["distance_to_goal"], info["collided"], info["done"])

        return jax.lax.scan(body, state, acts)[1]

    batched = jax.jit(jax.vmap(rollout))(core.to_device(scene_batch), core.to_device(episode_batch), actions)
    step = jax.jit(core.step, static_argnums=0)
    for b in (0, 3, 7):
        scene = core.to_device(scenes[episodes[b].scene_id])
        ep = core.to_device(arrays[b])
        state, _ = core.reset(params, scene, ep)
        for t in range(200):
            state, _, info = step(params, scene, ep, state, int(actions[b, t]))
            np.testing.assert_allclose(np.asarray(info["position"]), np.asarray(batched[0][b, t]), atol=1e-6)
            assert bool(info["collided"]) == bool(batched[2][b, t]) and bool(info["done"]) == bool(batched[3][b, t])
            np.testing.assert_allclose(float(info["distance_to_goal"]), float(batched[1][b, t]), rtol=1e-5)


def test_gridenv_protocol_and_metrics(dataset):
    out, _ = dataset
    episodes = load_episodes(str(out / "episodes/val_unseen/val_unseen.json.gz"))[:2]
    env = GridEnv(episodes, str(out / "scenes"), core.EnvParams(height=32, width=32))
    obs = env.reset()
    assert obs["rgb"].shape == (32, 32, 3) and obs["depth"].shape == (32, 32, 1) and obs["gps"].shape == (2,)
    np.testing.assert_allclose(obs["gps"], 0, atol=1e-6)
    steps = 0
    while not env.episode_over:
        env.step(env.oracle_action())
        steps += 1
    metrics = env.get_metrics()
    assert metrics["success"] == 1.0 and metrics["steps"] == steps and metrics["spl"] > 0.8
    pos, quat = env.agent_pose()
    assert pos.shape == (3,) and abs(np.linalg.norm(quat) - 1) < 1e-5
    ep = episodes[0]
    geo = env.geodesic_distance(ep.start_position, ep.goal_position)
    assert abs(geo - ep.geodesic_distance) < 0.1
    with pytest.raises(RuntimeError):
        env.step(1)
    env.close()


def test_a_described_start_turn_is_the_oracles_first_turn(tmp_path):
    """With describe_start_turn, an instruction opens with "turn/go left/right" exactly when the start heading is
    more than 30 degrees from the path's first segment, and that is the way the oracle turns first; nothing else
    changes (the episodes and the rest of their instructions are those made without it)."""
    def made(folder, describe, amount=False):
        make_dataset(str(folder), num_scenes=3, episodes_per_scene=12, seed=3, val_fraction=0.0, progress=False,
                     geodesic_range=(3.0, 8.0), describe_start_turn=describe, name_turn_amount=amount)
        return load_episodes(str(folder / "episodes/train/train.json.gz"))

    episodes, plain = made(tmp_path / "described", True), made(tmp_path / "plain", False)
    amounts = made(tmp_path / "amounts", True, amount=True)
    described, amount_words = 0, set()
    for e, p, a in zip(episodes, plain, amounts, strict=True):
        for variant in (e, a):
            assert (variant.start_rotation, variant.reference_path, variant.gt_actions) == \
                (p.start_rotation, p.reference_path, p.gt_actions)
            assert variant.instruction.lower().endswith(p.instruction.lower()), (variant.instruction, p.instruction)
        start_yaw = 2 * np.arctan2(e.start_rotation[1], e.start_rotation[3])
        d = np.subtract(e.reference_path[1], e.reference_path[0])
        offset = np.degrees(np.angle(np.exp(1j * (start_yaw - np.arctan2(-d[0], -d[2])))))  # wrapped to (-180, 180]
        words = e.instruction.lower().split()
        if abs(offset) <= 30:
            assert words[1].rstrip(",") not in ("left", "right"), e.instruction
            assert a.instruction == e.instruction
            continue
        described += 1
        side = "right" if offset > 0 else "left"  # yaw grows turning left: the path lies to the right
        assert words[0] in ("turn", "go") and words[1] == side + ",", (offset, e.instruction)
        amount = ["turn", "slightly", side] if abs(offset) <= 60 else ["turn", side] if abs(offset) <= 120 else \
            ["turn", "around", "to", "the", side]
        opening = a.instruction.lower().split(",")[0].split()
        assert opening == amount, (offset, a.instruction)
        amount_words.add(opening[1])
        assert e.gt_actions[0] == (3 if side == "right" else 2), (offset, e.gt_actions[:4])
    assert 0.2 < described / len(episodes) < 0.8  # half the starts are turned at random
    assert amount_words == {"slightly", "left", "right", "around"}  # every amount was drawn
    with pytest.raises(ValueError, match="needs describe_start_turn"):
        made(tmp_path / "bad", False, amount=True)


def test_make_episodes_cli_describes_start_turns(tmp_path, capsys):
    from streamvln_jax import cli

    assert cli.main(["make-episodes", "--out", str(tmp_path), "--num-scenes", "2", "--episodes-per-scene", "6",
                     "--geodesic", "3", "8", "--describe-start-turn"]) == 0
    episodes = load_episodes(str(tmp_path / "episodes/train/train.json.gz"))
    openings = [e.instruction.lower().split(",")[0] for e in episodes]
    assert any(o in ("turn left", "go left", "turn right", "go right") for o in openings), openings
    assert "wrote 2 scenes" in capsys.readouterr().out
    assert cli.main(["make-episodes", "--out", str(tmp_path / "bad"), "--name-turn-amount"]) == 2
    assert "add --describe-start-turn" in capsys.readouterr().err
