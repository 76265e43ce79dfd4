"""The quickstart pipeline at a small size: every stage produces its files and the table has every row."""

import argparse
import json
import os

import jax
import numpy as np
import pytest

from streamvln_jax import quickstart
from streamvln_jax.config import load_config
from streamvln_jax.errors import UserError
from streamvln_jax.model import load_pretrained
from streamvln_jax.model.params import host_init_params

# `streamvln-jax quickstart --size small` at the README table's commit, with the versions of constraints.txt
PINNED_LOSSES = {1: 7.0593414306640625, 2: 7.057660102844238}


def test_quickstart_small_end_to_end(tmp_path, capsys):
    out = tmp_path / "qs"
    args = argparse.Namespace(out=str(out), size="small", config=None, seed=0, overrides=[])
    assert quickstart.run(args) == 0
    for path in ("data/episodes/train/train.json.gz", "data/episodes/val_unseen/val_unseen.json.gz",
                 "tokenizer/tokenizer.json", "trajectories/annotations.json", "noisy/annotations.json",
                 "untrained/model.yaml", "train/model.yaml", "train/metrics.jsonl", "train/loss.png", "results.md",
                 "quickstart.json"):
        assert (out / path).exists(), path
    report = json.loads((out / "quickstart.json").read_text())
    metrics = [json.loads(line) for line in (out / "train" / "metrics.jsonl").read_text().splitlines() if line]
    assert [m["step"] for m in metrics][-1] == quickstart.SIZES["small"]["rounds"][-1]
    # The run's training losses, pinned: a change of code or of a dependency (constraints.txt) that moves training
    # fails here until these and the README's quickstart table are regenerated from a fresh install.
    assert {m["step"]: m["loss"] for m in metrics if "loss" in m} == pytest.approx(PINNED_LOSSES, rel=1e-6, abs=0)
    config = load_config(str(out / "train" / "config.yaml"))
    assert config.train.stop_loss_weight == 5  # the weighted-STOP loss ran
    # "untrained model" is the weights training started from
    _, untrained = load_pretrained(out / "untrained")
    start = host_init_params(config.model, config.train.seed, config.train.master_dtype)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(untrained), jax.tree.leaves(start)))
    assert [r["policy"] for r in report["rows"]] == ["random", "untrained model", "trained model", "oracle"]
    assert all(r["episodes"] == report["val_episodes"] > 0 for r in report["rows"])
    assert report["video"] and os.path.exists(report["video"])
    assert report["peak_rss_mib"] > 100 and report["children_peak_rss_mib"] >= 0  # JAX alone takes more
    table = capsys.readouterr().out
    for label in ("random", "untrained model", "trained model", "oracle", "NE (m)", "nDTW"):
        assert label in table
    # A second run reuses every stage and reproduces the same table.
    assert quickstart.run(args) == 0
    again = json.loads((out / "quickstart.json").read_text())
    assert again["rows"] == report["rows"]
    # ... but not data made for another recipe
    with pytest.raises(UserError, match=r"data/recipe.json: .*describe_start_turn=False.*describe_start_turn=True"):
        quickstart.run(argparse.Namespace(**vars(args), start_turn=True))
    # tools/learning_curve.py --measure evaluates a model exactly as the quickstart does
    curve = _tool_module("learning_curve")
    measure = ["--out", str(tmp_path / "measured"), "--size", "small", "--data", str(out), "--measure"]
    assert curve.main([*measure, str(out / "train")]) == 0
    trained = report["rows"][2]
    assert (tmp_path / "measured" / "measured.md").read_text().splitlines()[2].startswith(
        f"| {out / 'train'} | {trained['episodes']} | {trained['distance_to_goal']:.2f} | {100 * trained['success']:.1f}"
        f" | {100 * trained['oracle_success']:.1f} | {100 * trained['spl']:.1f} |")
    with pytest.raises(SystemExit, match="not a model folder"):
        curve.main([*measure, str(out)])
    # a co-trained curve makes the GridWorld-QA once and trains on the quickstart's co-training mixture
    args = curve.parse_args(["--out", str(tmp_path / "cotrained"), "--size", "small", "--data", str(out), "--cotrain"])
    recipe = curve.recipe_config(args)
    data = curve.prepare_data(args, recipe, args.out)
    assert data["qa"] == str(out / "gridworld_qa")
    config, pipeline = quickstart.train_pipeline(recipe, data["folders"], data["tokenizer"], data["qa"])
    assert config == quickstart.cotrain_config(recipe, [str(out / "trajectories")], str(out / "gridworld_qa"))
    assert list(pipeline.source_names) == ["nav", "gridworld_qa"] and min(pipeline.source_sizes) > 0


def test_rounds_chain_models_and_trajectory_folders(tmp_path, monkeypatch):
    """The stages of `--rounds 3,2 --noise 0.2`, each replaced by a recorder: round 1 collects DAgger
    trajectories with round 0's model, then trains from it on all three folders; the final model is train/."""
    calls = []
    monkeypatch.setattr(quickstart, "_make_data", lambda *a: None)
    monkeypatch.setattr(quickstart, "_tokenizer", lambda *a: None)
    monkeypatch.setattr(quickstart, "_episodes", lambda d: (["train episode"], ["val episode"]))
    monkeypatch.setattr(quickstart, "_untrained", lambda *a: None)
    monkeypatch.setattr(quickstart, "_collect", lambda eps, scenes, out, config, **kw: calls.append(
        ("collect", os.path.basename(out), kw.get("policy", "oracle"), kw.get("noise", 0.0))))
    monkeypatch.setattr(quickstart, "_train", lambda config, folders, out, tok, qa: calls.append(
        ("train", config.train.steps, config.train.init_checkpoint, [os.path.basename(f) for f in folders], out)))
    rates, real_round_config = [], quickstart._round_config

    def recording_round_config(*a):
        config = real_round_config(*a)
        rates.append(config.train)
        return config

    monkeypatch.setattr(quickstart, "_round_config", recording_round_config)
    row = dict(distance_to_goal=1.0, success=0.5, oracle_success=0.5, spl=0.5, ndtw=0.5, episodes=1)
    monkeypatch.setattr(quickstart, "_evaluate", lambda *a: [{"policy": "trained model", **row}])
    args = argparse.Namespace(out=str(tmp_path), size="small", config=None, seed=0, overrides=[], rounds="3,2",
                              beta=0.7, noise=0.2, continue_lr=0.25)
    assert quickstart.run(args) == 0
    # round 0 at the config's rates with its warm-up; round 1 continues at a quarter of them, no warm-up
    first, second = rates
    assert first.warmup_ratio > 0 and second.warmup_ratio == 0
    for key in ("learning_rate", "vision_learning_rate", "projector_learning_rate", "min_learning_rate"):
        assert getattr(second, key) == pytest.approx(0.25 * getattr(first, key))
    round0 = str(tmp_path / "train_round0")
    assert calls == [("collect", "trajectories", "oracle", 0.0), ("collect", "noisy", "oracle", 0.2),
                     ("train", 3, "", ["trajectories", "noisy"], round0),
                     ("collect", "dagger1", round0, 0.0),
                     ("train", 2, round0, ["trajectories", "noisy", "dagger1"], str(tmp_path / "train"))]
    report = json.loads((tmp_path / "quickstart.json").read_text())
    assert report["rounds"] == [3, 2] and report["beta"] == 0.7 and report["noise"] == 0.2
    assert report["continue_lr"] == 0.25


def test_rounds_beta_and_noise_options():
    args = argparse.Namespace(size="default", rounds="300,150", beta=0.25, noise=0.1, start_turn=True)
    size = quickstart._size(args)
    assert size["rounds"] == (300, 150) and size["beta"] == 0.25 and size["noise"] == 0.1 and size["start_turn"]
    plain = quickstart._size(argparse.Namespace(size="medium", start_turn=False))
    assert not plain["start_turn"] and not plain["turn_amount"]  # no start turn named, no amount
    with pytest.raises(UserError, match="--turn-amount .* add --start-turn"):
        quickstart._size(argparse.Namespace(size="default", turn_amount=True))
    assert quickstart._size(argparse.Namespace(size="small"))["rounds"] == quickstart.SIZES["small"]["rounds"]
    for bad in ("300,x", "300,0"):
        with pytest.raises(UserError, match="--rounds"):
            quickstart._size(argparse.Namespace(size="default", rounds=bad, beta=None))


def _tool_module(name: str):
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "tools", f"{name}.py")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_curves_success_breakdown_counts_by_start_heading_and_goal_distance():
    """Four episodes whose path starts along -z: headings 0, 20, 45 and -170 degrees from it (the last two turned
    away, beyond 30), goals 3, 6, 4 and 5 m (median 4.5); the first two succeed."""
    from streamvln_jax.vlnce.episodes import Episode

    curve = _tool_module("learning_curve")
    episodes = [Episode(episode_id=str(k), trajectory_id=str(k), scene_id="s", start_position=[0, 0, 0],
                        start_rotation=[0, np.sin(np.radians(deg) / 2), 0, np.cos(np.radians(deg) / 2)],
                        goal_position=[0, 0, -geo], goal_radius=3.0, reference_path=[[0, 0, 0], [0, 0, -2.0]],
                        instruction="go.", geodesic_distance=geo)
                for k, (deg, geo) in enumerate([(0, 3.0), (20, 6.0), (45, 4.0), (-170, 5.0)])]
    records = [{"episode_id": str(k), "metrics": {"success": float(k < 2)}} for k in range(4)]
    assert curve.success_breakdown(records, episodes) == {
        "facing the path": [2, 2], "turned away": [0, 2], "goal < 4.5 m": [1, 2], "goal >= 4.5 m": [1, 2]}
    # the turned-away starts: the oracle turns left 3 times then right 12 times; the model left 5 times, then left 4
    episodes[2].gt_actions, records[2]["actions"] = [2, 2, 2, 1, 0], [2, 2, 2, 2, 2, 1, 0]
    episodes[3].gt_actions, records[3]["actions"] = [3] * 12 + [1, 0], [2, 2, 2, 2, 3]
    episodes[1].gt_actions, records[1]["actions"] = [2, 1, 0], [2, 1, 0]  # facing the path: not counted
    assert curve.start_turns(records, episodes) == {"turned_away": 2, "same_way": 1, "opening_turns": (5.0, 3.0),
                                                    "model_turns_by_oracle_turns": {"1-4": 5.0, "5-8": None,
                                                                                    "9-12": None}}


def test_curves_pair_on_episodes_with_mcnemars_exact_test():
    from scipy.stats import binomtest

    curve = _tool_module("learning_curve")
    a = [{"episode_id": str(k), "metrics": {"success": float(k in (0, 1, 2))}} for k in range(5)]
    b = [{"episode_id": str(k), "metrics": {"success": float(k in (2, 3))}} for k in reversed(range(5))]
    assert curve.paired_successes(a, b) == {"both": 1, "only a": 2, "only b": 1, "neither": 1}
    with pytest.raises(SystemExit, match="different episodes"):
        curve.paired_successes(a, b[1:])
    for only_a, only_b in ((2, 1), (0, 9), (11, 39), (20, 20), (0, 0)):
        expected = binomtest(only_a, only_a + only_b, 0.5).pvalue if only_a + only_b else 1.0
        assert curve.mcnemar_exact_p(only_a, only_b) == pytest.approx(expected, rel=1e-9)


def test_medium_size_trains_the_learning_curve_recipe(tmp_path):
    """`quickstart --size medium` trains what `tools/learning_curve.py --size medium` measured: the same data
    sizes and the same config, but for where the curve keeps its checkpoints."""
    import dataclasses

    curve = _tool_module("learning_curve")
    medium = quickstart.SIZES["medium"]
    args = curve.parse_args(["--out", str(tmp_path), "--size", "medium", "--steps", str(medium["rounds"][0])])
    assert curve.recipe_size(args) == dict(medium)
    measured = curve.recipe_config(args)
    base = quickstart._config(argparse.Namespace(config=None, seed=0, overrides=[]), quickstart._size(
        argparse.Namespace(size="medium")))
    trained = quickstart._round_config(base, medium["rounds"][0], None)
    bookkeeping = dict(checkpoint_every=1, keep_checkpoints=1)
    assert dataclasses.replace(measured, train=dataclasses.replace(measured.train, **bookkeeping)) == \
        dataclasses.replace(trained, train=dataclasses.replace(trained.train, **bookkeeping))
    assert trained.data.curriculum_steps == 1000 and trained.train.steps == 3000 and medium["start_turn"] and \
        medium["turn_amount"]
    plain = curve.parse_args(["--out", str(tmp_path), "--size", "medium", "--no-start-turn"])
    assert not curve.recipe_size(plain)["start_turn"] and not curve.recipe_size(plain)["turn_amount"]
    side_only = curve.parse_args(["--out", str(tmp_path), "--size", "medium", "--no-turn-amount"])
    assert curve.recipe_size(side_only)["start_turn"] and not curve.recipe_size(side_only)["turn_amount"]
    for bad in (["--size", "huge"], ["--no-start-turn", "--data", str(tmp_path)], ["--turn-amount"]):
        with pytest.raises(SystemExit):
            curve.parse_args(["--out", str(tmp_path), *bad])


def test_diagnose_reads_actions_back_from_simulator_poses():
    """The label-alignment check of tools/diagnose_policy.py classifies the camera motion between the poses the
    simulator gives for a known action sequence, a blocked FORWARD (no motion) included."""
    from streamvln_jax.sim import geometry

    diagnose = _tool_module("diagnose_policy")
    actions = [1, 1, 2, 2, 3, 1, 1]  # FORWARD, LEFT, RIGHT; the last FORWARD is blocked by a wall
    position, yaw, poses = np.zeros(3, np.float32), 0.3, []
    for t, action in enumerate([None, *actions]):
        if action == 1 and t < len(actions):
            position = position + np.float32(0.25) * np.array([-np.sin(yaw), 0.0, -np.cos(yaw)], np.float32)
        yaw += {2: np.radians(15.0), 3: -np.radians(15.0)}.get(action, 0.0)
        poses.append(np.asarray(geometry.camera_to_world(position, np.float32(yaw), 1.25)))
    motion = diagnose.observed_motion(np.stack(poses))
    assert motion.tolist() == [1, 1, 2, 2, 3, 1, 0]
    np.testing.assert_allclose(diagnose.camera_yaw(np.stack(poses))[0], 0.3, atol=1e-5)
