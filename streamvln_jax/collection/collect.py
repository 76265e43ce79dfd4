"""`collect`: writes the trajectories of a list of episodes into a trajectory folder, each indexed as soon as it is
finished (docs/data_format.md).

Collection is incremental: each finished trajectory is indexed at once in DIR/collect_log.jsonl, and
annotations.json is rewritten from it atomically (see INDEX_COST), so a killed run loses only the episode in
progress, and rerunning the same command continues where it stopped. A rerun into an existing folder extends
it and never rewrites what is there (collection.log.CollectionLog). DIR/provenance.json names what produced the
folder: a run with another policy, settings or episode file is refused (overwrite moves the old folder aside),
and so is a second collection into a folder being written (collect.lock).
"""

from __future__ import annotations

import os

from streamvln_jax.collection.episode import CollectStats, Stepper, collect_episode
from streamvln_jax.collection.log import CollectionLog

# annotations.json is rewritten after a trajectory unless the last rewrite took over 1/INDEX_COST of the time
# since: every trajectory for small folders, rewrites at most ~5% of the run for large ones (about 0.3 s for
# 10,000 records). The collection log, appended per trajectory, is what resuming reads.
INDEX_COST = 20
LOCK = "collect.lock"


def collect(episodes, scenes_dir: str, out_dir: str, config, policy: str = "oracle", beta: float = 0.5,
            seed: int = 0, dataset: str = "gridworld", progress: bool = True, noise: float = 0.0,
            episodes_file: str | None = None, overwrite: bool = False) -> CollectStats:
    """Writes the trajectories of `episodes` to out_dir, each indexed as soon as it is finished; returns counts.

    Resumable: episodes the folder's collection log already holds (written or skipped) are not collected again,
    so a rerun after a crash continues where it stopped, and a rerun with more episodes extends the folder.
    Nothing indexed is ever rewritten: a folder of another producer (provenance.json: policy, params, settings,
    episode file; moved aside with `overwrite`), an episode logged with other settings, or a video folder that
    no index knows and no log of this folder explains, is a UserError. One collection writes a folder at a time
    (collect.lock: a second is refused, naming the first's pid and host)."""
    from streamvln_jax.vlnce.files import FolderLock
    from streamvln_jax.vlnce.provenance import claim

    settings = collection_settings(config, policy, beta, seed, noise)
    claim(out_dir, collection_producer(policy, settings, episodes_file), _holds_collection, overwrite,
          defaults={"settings": settings_defaults()})
    with FolderLock(os.path.join(out_dir, LOCK)).acquire_or_raise(out_dir):
        return _collect(episodes, scenes_dir, out_dir, config, settings, policy, beta, seed, dataset, progress,
                        noise)


def _holds_collection(folder: str) -> bool:
    return os.path.exists(os.path.join(folder, CollectionLog.NAME))


def collection_producer(policy: str, settings: dict, episodes_file: str | None) -> dict:
    """What a collection folder depends on (vlnce.provenance): the policy and its params, the settings, the
    episode file."""
    from streamvln_jax.vlnce.provenance import checkpoint_hash, file_hash

    producer = {"policy": settings["policy"]}
    if policy != "oracle":
        producer["params"] = checkpoint_hash(policy)
    return {**producer, "settings": {k: v for k, v in settings.items() if k != "policy"},
            "episodes": file_hash(episodes_file) if episodes_file else None}


def _collect(episodes, scenes_dir, out_dir, config, settings, policy, beta, seed, dataset, progress,
             noise) -> CollectStats:
    import time

    import numpy as np
    from tqdm import tqdm

    from streamvln_jax.data.trajectories import video_name, write_annotations, write_episode
    from streamvln_jax.errors import UserError
    from streamvln_jax.eval.rollout import to_device
    from streamvln_jax.sim import core
    from streamvln_jax.sim.gridworld import SceneStore

    videos = [video_name(e.scene_name, dataset, _record_id(e, i)) for i, e in enumerate(episodes)]
    log = CollectionLog(out_dir)
    todo = log.plan(episodes, videos, settings, settings_defaults())  # checks every episode before anything is written
    log.begin()
    stats = CollectStats(already_done=len(episodes) - len(todo), kept=log.kept)
    if todo:
        driver = None  # the DAgger policy (the agent at batch 1)
        if policy != "oracle":
            from streamvln_jax.eval.runner import build_policy

            driver = build_policy(policy, config, 1).jitted
        sim_params = core.EnvParams.from_config(config.sim, render=True)
        store = SceneStore(scenes_dir, [episodes[i].scene_id for i in todo], sim_params.agent_radius)
        stepper = Stepper(sim_params)
        index_due = 0.0  # monotonic time after which annotations.json is rewritten
        for index in tqdm(todo, desc="collect", unit="episode", disable=not progress):
            episode, video = episodes[index], videos[index]
            scene = to_device(store[episode.scene_id])
            arrays = to_device(store.episode_arrays(episode, waypoint_fields=True))
            rng = np.random.default_rng([seed, _episode_key(episode)])  # a resumed run draws what a whole run does
            trajectory = collect_episode(stepper, scene, arrays, episode, driver, beta, rng, stats, noise)
            if trajectory is None:
                stats.skipped_long += 1
                log.add(episode, video, settings, None)
                continue
            record = write_episode(log.staging(), _record_id(episode, index), video, trajectory.rgb,
                                   trajectory.actions, [episode.instruction], trajectory.depth, trajectory.poses)
            log.add(episode, video, settings, record)
            stats.written += 1
            if time.monotonic() >= index_due:
                started = time.monotonic()
                write_annotations(out_dir, log.records())
                index_due = time.monotonic() + INDEX_COST * (time.monotonic() - started)
        if log.records():
            write_annotations(out_dir, log.records())
        log.finish()
    if not log.records():
        raise UserError(f"collect: no trajectory written to {out_dir} ({stats.skipped_long} skipped as too long)")
    return stats


def settings_defaults() -> dict:
    """The config sections of `collection_settings` at their defaults (what a record written before a setting
    existed was collected with)."""
    from streamvln_jax.config import AgentConfig, SimConfig, to_dict

    return {"sim": to_dict(SimConfig()), "agent": to_dict(AgentConfig())}


def collection_settings(config, policy: str, beta: float, seed: int, noise: float = 0.0) -> dict:
    """What a trajectory depends on besides its episode: logged with it, compared when an episode is rerun."""
    import json

    from streamvln_jax.config import to_dict
    from streamvln_jax.errors import UserError

    if not 0.0 <= beta <= 1.0:
        raise UserError(f"--beta must be in [0, 1], got {beta}")
    if not 0.0 <= noise <= 1.0:
        raise UserError(f"--noise must be in [0, 1], got {noise}")

    settings = {"policy": policy, "sim": to_dict(config.sim)}
    if policy != "oracle":  # the oracle is deterministic: beta, seed and the agent do not change its output
        settings.update(policy=os.path.abspath(policy), beta=beta, seed=seed, agent=to_dict(config.agent))
    if noise > 0:
        settings.update(noise=noise, seed=seed)
    return json.loads(json.dumps(settings))


def _record_id(episode, index: int) -> int:
    return int(episode.episode_id) if episode.episode_id.isdigit() else index


def _episode_key(episode) -> int:
    import zlib

    return int(episode.episode_id) if episode.episode_id.isdigit() else zlib.crc32(episode.episode_id.encode())
