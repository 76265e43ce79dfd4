"""The grain pipeline: determinism, global shuffle, sharding, resume from iterator state, skipped samples."""

import json
import math
import os

import numpy as np
import pytest
from data_helpers import small_frame_config, tiny_tokenizer, write_flat_colour_dataset

from streamvln_jax.data import pipeline, windows
from streamvln_jax.errors import UserError

LENGTHS = [5, 9, 17, 4, 3, 12, 20, 8]  # 3 raw actions: no window (counted); 8 = W: one window only


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("traj")
    write_flat_colour_dataset(root, LENGTHS, instructions_per_episode=2)
    return str(root)


def _all_specs():
    return set(windows.window_specs([[-1] * n for n in LENGTHS], [2] * len(LENGTHS), 8))


def _pipe(dataset, batch_size=2, seed=1, shard=(0, 1), *overrides):
    cfg = small_frame_config(*overrides)
    return pipeline.make_train_pipeline(cfg, tiny_tokenizer(), [dataset], batch_size, seed, shard[0], shard[1])


def _take(iterator, n):
    return [next(iterator) for _ in range(n)]


def _assert_same_batches(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_one_epoch_sees_every_window_once_with_fixed_shapes(dataset):
    pipe = _pipe(dataset, batch_size=1)
    assert pipe.num_windows == len(_all_specs()) == pipe.batches_per_epoch
    assert pipe.episodes_skipped == {"fewer than 4 actions": 1}
    batches = _take(iter(pipe.dataset), pipe.num_windows)
    assert {tuple(b["sample_ids"][0]) for b in batches} == _all_specs()
    for b in batches:
        assert b["input_ids"].shape[1] in (256, 512) and b["frames"].shape == (1, 6, 56, 56, 3)
        assert b["input_ids"].dtype == np.int32 and b["frames"].dtype == np.uint8 and b["attention_mask"].dtype == bool
        # every visual slot points inside the real frames
        vis = b["visual_index"][0]
        assert vis.max() < b["frame_mask"][0].sum() * 4
    order = [tuple(b["sample_ids"][0]) for b in batches]
    assert order != sorted(order)  # globally shuffled


def test_same_seed_same_batches_other_seed_other_order(dataset):
    _assert_same_batches(_take(iter(_pipe(dataset).dataset), 4), _take(iter(_pipe(dataset).dataset), 4))
    a = [b["sample_ids"].tolist() for b in _take(iter(_pipe(dataset, seed=1).dataset), 4)]
    b = [b["sample_ids"].tolist() for b in _take(iter(_pipe(dataset, seed=2).dataset), 4)]
    assert a != b


def test_shards_are_disjoint_and_cover_the_epoch(dataset):
    seen = []
    for index in range(2):
        pipe = _pipe(dataset, 1, 1, (index, 2))
        seen.append({tuple(b["sample_ids"][0]) for b in _take(iter(pipe.dataset), pipe.batches_per_epoch)})
    assert not seen[0] & seen[1]
    assert len(seen[0] | seen[1]) >= len(_all_specs()) - 1  # an odd count leaves one window to the next epoch


def test_resume_from_state_sees_the_same_batches(dataset, tmp_path):
    run = iter(_pipe(dataset).dataset)
    _take(run, 5)  # crosses into the second epoch (13 windows -> 6 batches of 2 per epoch)
    state = json.loads(json.dumps(run.get_state()))  # what grain's orbax handler writes
    expected = _take(run, 4)
    fresh = iter(_pipe(dataset).dataset)
    fresh.set_state(state)
    _assert_same_batches(_take(fresh, 4), expected)


def test_resume_through_grain_checkpoint_handler(dataset, tmp_path):
    import grain
    from etils import epath

    run = iter(_pipe(dataset).dataset)
    _take(run, 3)
    grain.checkpoint.CheckpointHandler().save(epath.Path(tmp_path), item=run)
    expected = _take(run, 2)
    fresh = iter(_pipe(dataset).dataset)
    grain.checkpoint.CheckpointHandler().restore(epath.Path(tmp_path), item=fresh)
    _assert_same_batches(_take(fresh, 2), expected)


def test_worker_processes_give_the_same_batches_and_resume(dataset):
    serial = _take(iter(_pipe(dataset).dataset), 4)
    run = iter(_pipe(dataset, 2, 1, (0, 1), "data.num_workers=1").dataset)
    try:
        _assert_same_batches(_take(run, 2), serial[:2])
        state = run.get_state()
    finally:
        run.close()
    fresh = iter(_pipe(dataset, 2, 1, (0, 1), "data.num_workers=1").dataset)
    try:
        fresh.set_state(state)
        _assert_same_batches(_take(fresh, 2), serial[2:])
    finally:
        fresh.close()


def test_augmentation_is_deterministic_in_the_pipeline(dataset):
    plain = _take(iter(_pipe(dataset).dataset), 2)
    aug1 = _take(iter(_pipe(dataset, 2, 1, (0, 1), "data.augment=true").dataset), 2)
    aug2 = _take(iter(_pipe(dataset, 2, 1, (0, 1), "data.augment=true").dataset), 2)
    _assert_same_batches(aug1, aug2)
    assert not np.array_equal(aug1[0]["frames"], plain[0]["frames"])
    np.testing.assert_array_equal(aug1[0]["sample_ids"], plain[0]["sample_ids"])


def test_undecodable_frame_skips_its_windows_and_counts_them(tmp_path, caplog):
    records = write_flat_colour_dataset(tmp_path, [9, 9, 9])
    path = os.path.join(tmp_path, records[1]["video"], "rgb", "001.jpg")
    data = open(path, "rb").read()
    with open(path, "wb") as f:  # truncated: found when decoding (the index-time header check is off here)
        f.write(data[: len(data) // 2])
    pipe = pipeline.make_train_pipeline(small_frame_config(), tiny_tokenizer(), [str(tmp_path)], 1, 1, 0, 1,
                                        verify_frames=False)
    assert pipe.num_windows == 6
    with caplog.at_level("WARNING", logger="streamvln_jax.data.pipeline"):
        seen = [tuple(b["sample_ids"][0]) for b in _take(iter(pipe.dataset), 4)]
    assert all(s[0] != 1 for s in seen)  # every window of episode 1 uses frame 0 (directly or as memory)
    assert pipe.windows_skipped.counts == {"unreadable frame": 2}
    assert sum("id=1" in r.getMessage() for r in caplog.records) == 1  # named once


def test_too_long_windows_are_skipped(dataset):
    pipe = _pipe(dataset, 1, 1, (0, 1), "data.length_buckets=[115]")  # only 1-turn windows (~105 tokens) fit
    got = _take(iter(pipe.dataset), 3)
    assert all(b["input_ids"].shape == (1, 115) and b["frame_mask"].sum() == 1 for b in got)
    assert pipe.windows_skipped.counts["too long"] > 0


def test_a_pipeline_that_skips_everything_stops_with_an_error(dataset):
    pipe = _pipe(dataset, 1, 1, (0, 1), "data.length_buckets=[64]")
    with pytest.raises(UserError, match="every sample.*too long"):
        next(iter(pipe.dataset))


def test_too_few_windows_for_a_batch_is_refused(dataset):
    with pytest.raises(UserError, match="cannot fill one batch of 64"):
        _pipe(dataset, batch_size=64)


def _episode(batch) -> int:
    return int(batch["sample_ids"][0][0])


def test_curriculum_draws_the_shortest_trajectories_first_then_epochs(dataset):
    ramp, start = 12, 0.25
    pipe = _pipe(dataset, 1, 1, (0, 1), f"data.curriculum_steps={ramp}", f"data.curriculum_start={start}")
    batches = _take(iter(pipe.dataset), ramp + pipe.num_windows)
    by_length = sorted(LENGTHS[e] for e, _, _ in _all_specs())  # each window's trajectory length, shortest first
    for i, b in enumerate(batches[:ramp]):
        eligible = math.ceil((start + (1 - start) * i / ramp) * len(by_length))
        assert LENGTHS[_episode(b)] <= by_length[eligible - 1], i
    assert LENGTHS[_episode(batches[0])] <= by_length[math.ceil(start * len(by_length)) - 1]
    assert {tuple(b["sample_ids"][0]) for b in batches[ramp:]} == _all_specs()  # then whole epochs
    run = iter(pipe.dataset)
    _take(run, 5)
    state = json.loads(json.dumps(run.get_state()))
    fresh = iter(pipe.dataset)
    fresh.set_state(state)
    _assert_same_batches(_take(fresh, 4), batches[5:9])  # resumes mid-ramp


def test_curriculum_order_grows_uniformly_over_the_easiest_elements():
    from streamvln_jax.data.mixture import CurriculumOrder

    n, ramp = 50, 4000
    difficulty = np.random.default_rng(0).permutation(n)  # element k has rank difficulty[k]
    order = CurriculumOrder(np.arange(n)[:, None], difficulty, ramp, 0.2, seed=3)
    ranks = np.array([difficulty[int(order[i][0])] for i in range(ramp)])
    eligible = np.array([order.eligible(i) for i in range(ramp)])
    assert eligible[0] == 10 and eligible[-1] == 50 and np.all(np.diff(eligible) >= 0)
    assert np.all(ranks < eligible)
    # uniform over the eligible prefix: the mean of rank / eligible is 1/2 - 1/(2 * eligible) on average
    np.testing.assert_allclose(np.mean((ranks + 0.5) / eligible), 0.5, atol=0.02)
    # resumable: a fresh order gives the same elements at any index
    again = CurriculumOrder(np.arange(n)[:, None], difficulty, ramp, 0.2, seed=3)
    probe = (0, 1999, ramp, ramp + 77)
    assert [int(again[i][0]) for i in probe] == [int(order[i][0]) for i in probe]


def test_curriculum_settings_are_checked(dataset):
    from streamvln_jax.config import ConfigError

    with pytest.raises(ConfigError, match="data.curriculum_start"):
        small_frame_config("data.curriculum_start=0")
    with pytest.raises(ConfigError, match="data.curriculum_steps"):
        small_frame_config("data.curriculum_steps=-1")
    nav_only = json.dumps([{"name": "nav", "kind": "trajectories", "annotations": [{"path": dataset}]}])
    cfg = small_frame_config("data.curriculum_steps=4", f"mixture.sources={nav_only}")
    with pytest.raises(UserError, match="data.curriculum_steps.*mixture.sources"):
        pipeline.make_train_pipeline(cfg, tiny_tokenizer(), [], 1, 0, 0, 1)
