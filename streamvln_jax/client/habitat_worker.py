"""Score R2R-CE / RxR-CE episodes in Habitat through the policy server, without JAX.

    python -m streamvln_jax.client.habitat_worker --episodes data/r2r/val_unseen/val_unseen.json.gz \\
        --server ws://gpu-box:8000 --out results/r2r --rank 0 --world-size 4
    python -m streamvln_jax.client.habitat_worker --merge --out results/r2r

Runs under habitat's Python (3.9, conda) with NumPy, msgpack and websockets; habitat is imported only inside the
Habitat env factory. Each episode streams as the official loop does (docs/streamvln_facts.md, "Streaming inference"):
the instruction at open/reset, then RGB + depth + pose each time the action queue is empty, the returned actions
executed one by one until STOP or the step limit. Metrics come from streamvln_jax.vlnce.metrics (nDTW from the `_gt`
files); the results JSONL has the records and file names of `streamvln-jax eval`, and a rerun skips the episodes done.
A split without goals gives the leaderboard files instead (streamvln_jax.vlnce.submission). Tested against the real
habitat-lab 0.2.4 (tests/test_worker_habitat.py). `python -m streamvln_jax.sim.worker --scenes DIR` runs this loop
over GridWorld-CE instead (that path imports JAX and lives in `sim`, above this package); `main(simulators=...)`
takes such back-ends.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import List, Optional, Sequence

import numpy as np

from streamvln_jax.errors import UserError, comma_list, run_command
from streamvln_jax.vlnce.actions import STOP
from streamvln_jax.vlnce.camera import camera_to_world, pinhole
from streamvln_jax.vlnce.episodes import DEFAULT_RXR_ROLES, filter_episodes, load_episodes
from streamvln_jax.vlnce.files import write_json_atomic
from streamvln_jax.vlnce.metrics import episode_metrics, format_summary, json_metrics, summarize
from streamvln_jax.vlnce.provenance import file_hash
from streamvln_jax.vlnce.results import (RESULTS, SUMMARY, ResultWriter, claim_results, done_keys,  # noqa: F401
                                        episode_key, merge_results, read_results, results_path, shard_episodes)
from streamvln_jax.vlnce.submission import path_entry, write_leaderboard_files


# docs/streamvln_facts.md, "Habitat settings", "RxR-CE settings": the simulator settings of the two ways the
# benchmarks are run. StreamVLN scores R2R-CE and RxR-CE alike with its R2R settings (config/vln_r2r.yaml on
# habitat-lab 0.2.4); the RxR-Habitat challenge ranks only runs with its own camera and motion. hfov and
# turn_angle are ints: habitat-lab's structured config rejects 79.0.
SETTINGS = {
    "streamvln": {
        "width": 640, "height": 480, "hfov": 79, "forward_step_size": 0.25, "turn_angle": 15,
        "max_episode_steps": 500, "success_distance": 3.0, "allow_sliding": True, "camera_height": 1.25,
        "agent_height": 1.5, "agent_radius": 0.1, "min_depth": 0.0, "max_depth": 10.0,
    },
    "rxr-habitat": {
        "width": 640, "height": 480, "hfov": 79, "forward_step_size": 0.25, "turn_angle": 30,
        "max_episode_steps": 500, "success_distance": 3.0, "allow_sliding": False, "camera_height": 0.88,
        "agent_height": 0.88, "agent_radius": 0.18, "min_depth": 0.5, "max_depth": 5.0,
    },
}


# ----------------------------------------------------------------------------------------------------------------
# Simulators: reset(episode) -> obs, step(action) -> obs, episode_over, frame(obs), finish(actions) -> metrics,
# path() -> the pose log or None, close()


DEFAULT_HABITAT_CONFIG = "benchmark/nav/vln_r2r.yaml"


def _import_habitat(extensions: Sequence[str]):
    """habitat, then each `--habitat-import` module (they register datasets, measures or simulators with
    habitat's registry), then our own measures for the names StreamVLN's config uses."""
    import importlib

    try:
        import habitat
    except ImportError as err:
        raise UserError(f"--sim habitat needs habitat-lab 0.2.4 and habitat-sim 0.2.4 in this Python "
                        f"({err}); see docs/habitat_evaluation.md") from None
    for name in extensions:
        try:
            importlib.import_module(name)
        except ImportError as err:
            raise UserError(f"--habitat-import {name}: {err}") from None
    from streamvln_jax.client.habitat_measures import register_measures

    register_measures()
    return habitat


def _require_registered(hab, config_path: str) -> None:
    """One line naming what the config asks for and no imported module registered (habitat itself would fail
    later, with an assertion, after loading the dataset; docs/streamvln_facts.md, "habitat-lab 0.2.4 without
    habitat-sim")."""
    from habitat.core.registry import registry

    def missing(kind: str, key: str, type_name: str) -> UserError:
        return UserError(f"{config_path}: {key} is {kind} {type_name!r}, which habitat-lab 0.2.4 does not "
                         f"register; pass --habitat-import MODULE naming the module that registers it (StreamVLN's and "
                         f"VLN-CE's habitat_extensions register theirs)")

    if registry.get_dataset(hab.dataset.type) is None:
        raise missing("the dataset type", "habitat.dataset.type", hab.dataset.type)
    if registry.get_simulator(hab.simulator.type) is None:
        raise missing("the simulator", "habitat.simulator.type", hab.simulator.type)
    for name, measure in hab.task.measurements.items():
        if registry.get_measure(measure.type) is None:
            raise missing("the measure", f"habitat.task.measurements.{name}.type", measure.type)


class HabitatAdapter:
    """habitat.Env with one of SETTINGS (written against habitat-lab 0.2.4 and tested with it;
    docs/habitat_evaluation.md lists every call). habitat loads only the scenes of `episodes`. Positions and
    distance_to_goal are logged after reset and every step and scored with streamvln_jax.vlnce.metrics (the same
    code as the JAX runner); with `log_poses` (always when `scored=False`: a split without goals, whose
    measurements are switched off) the per-step pose log goes into the record, for the leaderboard files."""

    def __init__(self, episodes, episodes_path: str, split: str, scenes_dir: Optional[str],
                 config_path: Optional[str], dataset_type: str, scored: bool = True,
                 max_steps: Optional[int] = None, settings: str = "streamvln", extensions: Sequence[str] = (),
                 log_poses: bool = False):
        habitat = _import_habitat(extensions)
        from habitat.config import read_write
        from habitat.config.default import get_config

        config_path = config_path or DEFAULT_HABITAT_CONFIG
        config = get_config(config_path)
        self.settings = s = SETTINGS[settings]
        with read_write(config):
            hab = config.habitat
            hab.environment.max_episode_steps = max_steps or s["max_episode_steps"]
            hab.environment.iterator_options.shuffle = False
            hab.environment.iterator_options.max_scene_repeat_steps = 50000
            hab.simulator.forward_step_size = s["forward_step_size"]
            hab.simulator.turn_angle = s["turn_angle"]
            hab.simulator.habitat_sim_v0.allow_sliding = s["allow_sliding"]
            agent = hab.simulator.agents.main_agent
            agent.height, agent.radius = s["agent_height"], s["agent_radius"]
            for name in ("rgb_sensor", "depth_sensor"):
                sensor = agent.sim_sensors[name]
                sensor.width, sensor.height, sensor.hfov = s["width"], s["height"], s["hfov"]
                sensor.position = [0.0, s["camera_height"], 0.0]
            agent.sim_sensors.depth_sensor.min_depth = s["min_depth"]
            agent.sim_sensors.depth_sensor.max_depth = s["max_depth"]
            agent.sim_sensors.depth_sensor.normalize_depth = True
            if scored:
                hab.task.measurements.success.success_distance = s["success_distance"]
            else:
                hab.task.measurements = {}  # distance_to_goal and the rest need goals, which this split has not
            hab.dataset.type = dataset_type
            hab.dataset.split = split
            hab.dataset.data_path = episodes_path
            # habitat.Env loads the first episode's scene when it is built: only this run's scenes may be it
            hab.dataset.content_scenes = sorted({e.scene_name for e in episodes})
            if scenes_dir:
                hab.dataset.scenes_dir = scenes_dir
        _require_registered(config.habitat, config_path)
        self.env = habitat.Env(config=config)
        self.scored = scored
        self.log_poses = log_poses or not scored
        self._by_id = {str(e.episode_id): e for e in self.env.episodes}
        missing = [e.episode_id for e in episodes if e.episode_id not in self._by_id]
        if missing:
            self.env.close()
            raise UserError(f"{len(missing)} episode(s) (e.g. {missing[0]!r}) are not in habitat's "
                            f"dataset {episodes_path} (split {split}, type {dataset_type})")
        self.image_size = (s["height"], s["width"])
        self.intrinsics = pinhole(s["height"], s["width"], s["hfov"])
        self._positions: List[np.ndarray] = []
        self._distances: List[float] = []
        self._path: List[dict] = []

    def _log(self, stopped: bool) -> None:
        state = self.env.sim.get_agent_state()
        q = state.rotation
        self._positions.append(np.asarray(state.position, np.float64))
        if self.log_poses:
            self._path.append(path_entry(state.position, (q.x, q.y, q.z, q.w), stopped))
        if self.scored:
            self._distances.append(float(self.env.get_metrics()["distance_to_goal"]))

    def reset(self, episode) -> dict:
        self.env.current_episode = self._by_id[episode.episode_id]
        obs = self.env.reset()
        self._positions, self._distances, self._path = [], [], []
        self._log(False)
        return obs

    def step(self, action: int) -> dict:
        obs = self.env.step(int(action))
        self._log(int(action) == STOP)
        return obs

    @property
    def episode_over(self) -> bool:
        return self.env.episode_over

    def frame(self, obs: dict):
        s = self.settings
        depth = np.asarray(obs["depth"], np.float64)[..., 0] * (s["max_depth"] - s["min_depth"]) + s["min_depth"]
        state = self.env.sim.get_agent_state()
        q = state.rotation
        return np.asarray(obs["rgb"])[..., :3], depth, camera_to_world(state.position, (q.x, q.y, q.z, q.w),
                                                                       s["camera_height"])

    def finish(self, actions: List[int], episode) -> Optional[dict]:
        if not self.scored:
            return None
        stopped = bool(actions) and actions[-1] == STOP
        return episode_metrics(np.stack(self._positions), np.asarray(self._distances), stopped,
                               episode.gt_locations, self.settings["success_distance"])

    def path(self) -> Optional[List[dict]]:
        """The pose log of the episode (start pose, then one entry per step), or None without `log_poses`."""
        return list(self._path) if self.log_poses else None

    def close(self) -> None:
        self.env.close()


# ----------------------------------------------------------------------------------------------------------------
# The loop


def run_episode(client, sim, episode) -> dict:
    """One episode through the server (docs/streamvln_facts.md, "Streaming inference"): a model call whenever
    the action queue is empty, its actions executed one by one; no action parsed means STOP, as in the official
    `parse_actions`. Opens a session the first time (or after a failed open), resets it afterwards."""
    obs = sim.reset(episode)
    if client.session is not None:
        client.reset(episode.instruction)
    else:
        client.open(episode.instruction, image_size=sim.image_size, intrinsics=sim.intrinsics)
    queue: List[int] = []
    actions: List[int] = []
    server_ms: List[float] = []
    while not sim.episode_over:
        if not queue:
            rgb, depth, pose = sim.frame(obs)
            reply = client.step(rgb, depth=depth, pose=pose)
            server_ms.append(reply["timings"].get("server_ms", math.nan))
            queue = list(reply["actions"]) or [STOP]
        action = queue.pop(0)
        obs = sim.step(action)
        actions.append(int(action))
    metrics = sim.finish(actions, episode)
    timed = [ms for ms in server_ms if math.isfinite(ms)]
    record = {"scene_id": episode.scene_id, "episode_id": episode.episode_id,
              "trajectory_id": episode.trajectory_id, "metrics": None if metrics is None else json_metrics(metrics),
              "steps": len(actions), "actions": actions,
              "server_ms_mean": float(np.mean(timed)) if timed else None}
    if episode.instruction_id is not None:  # RxR: the key of its leaderboard file
        record["instruction_id"] = episode.instruction_id
    if getattr(client, "instruction_truncated", False):
        record["instruction_truncated"] = True
    path = sim.path()
    if path is not None:
        record["path"] = path
    return record


def failed_record(episode, err: BaseException) -> dict:
    """What a failed episode leaves in the results: its ids and the reason (never its metrics)."""
    return {"scene_id": episode.scene_id, "episode_id": episode.episode_id,
            "trajectory_id": episode.trajectory_id, "metrics": None, "error": f"{type(err).__name__}: {err}"}


def _progress_line(rank: int, index: int, total: int, record: dict, seconds: float) -> str:
    head = f"[rank {rank}] {index}/{total} episode {record['episode_id']}"
    if record.get("error"):
        return f"{head}: FAILED ({record['error']}) ({seconds:.0f} s)"
    m = record["metrics"]
    flags = " (instruction truncated)" if record.get("instruction_truncated") else ""
    if m is None:
        return f"{head}: steps {record['steps']}{flags} ({seconds:.0f} s)"
    ne = "unreachable goal" if m["distance_to_goal"] is None else f"{m['distance_to_goal']:.2f}"
    return (f"{head}: steps {record['steps']} success {m['success']:.0f} spl {m['spl']:.3f} "
            f"ne {ne}{flags} ({seconds:.0f} s)")


def evaluate(client, sim, episodes: Sequence, out_dir: str, rank: int = 0, world_size: int = 1,
             limit: Optional[int] = None, progress: bool = True, retry_failed: bool = False,
             producer: Optional[dict] = None, overwrite: bool = False) -> List[dict]:
    """This rank's share of the first `limit` of `episodes`, skipping those already in the results files (resume;
    failed ones too unless `retry_failed`); appends to the rank's results file and returns the new records. An
    episode that fails (a server error reply, a timeout, a simulator exception) is recorded with its reason and the
    rank goes on; a lost connection propagates (nothing recorded: the rerun redoes it).
    With a `producer` (worker_producer), the folder is claimed for it first (vlnce.provenance)."""
    mine = shard_episodes(episodes[:limit], rank, world_size)
    if producer is not None:
        claim_results(out_dir, producer, overwrite)
    done = done_keys(read_results(out_dir), retry_failed)
    todo = [e for e in mine if episode_key(e.scene_id, e.episode_id) not in done]
    if progress:
        print(f"[rank {rank}] {len(mine) - len(todo)} of {len(mine)} episodes already in {out_dir}, "
              f"{len(todo)} to run", file=sys.stderr, flush=True)
    written: List[dict] = []
    started = time.time()
    with ResultWriter(results_path(out_dir, rank, world_size)) as writer:
        for index, episode in enumerate(todo, 1):
            try:
                record = run_episode(client, sim, episode)
            except ConnectionError:
                raise
            except Exception as err:  # one episode's failure must not end the rank
                record = failed_record(episode, err)
            writer.write(record)
            written.append(record)
            if progress:
                print(_progress_line(rank, index, len(todo), record, time.time() - started), file=sys.stderr,
                      flush=True)
    return written


def build_parser(simulators: Sequence[str] = ()) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m streamvln_jax.client.habitat_worker",
                                     description=__doc__.strip().splitlines()[0])
    parser.add_argument("--episodes", help="R2R-CE / RxR-CE episode file (.json.gz); may contain {split}, {role}")
    parser.add_argument("--server", default="ws://127.0.0.1:8000", help="policy server URL")
    parser.add_argument("--out", default="results/habitat", help="results folder (results*.jsonl, summary.json)")
    parser.add_argument("--rank", type=int, default=0, help="this worker's index (default 0)")
    parser.add_argument("--world-size", type=int, default=1, help="number of workers (default 1)")
    parser.add_argument("--split", default="val_unseen", help="split name, substituted for {split} (default val_unseen)")
    parser.add_argument("--gt", help="the _gt file for nDTW (default: found beside --episodes)")
    parser.add_argument("--roles", help="RxR roles to keep, comma-separated: guide, follower (default guide)")
    parser.add_argument("--languages", help="RxR languages to keep, comma-separated, of en-US, en-IN, hi-IN, te-IN "
                        "(default all)")
    parser.add_argument("--limit", type=int, help="only the first N episodes of the file, shared among the ranks "
                        "(smoke tests)")
    parser.add_argument("--episode-ids", help="only these episode ids, comma-separated")
    parser.add_argument("--scene-names", help="only these scenes (scan names or scene_ids), comma-separated")
    parser.add_argument("--retry-failed", action="store_true",
                        help="run again the episodes recorded as failed (by default a rerun skips them)")
    parser.add_argument("--reconnect", type=int, default=3,
                        help="reconnect this many times when the server connection is lost (default 3)")
    parser.add_argument("--reconnect-wait", type=float, default=10.0, help="seconds between reconnects (default 10)")
    parser.add_argument("--sim", choices=("habitat", *simulators), default="habitat", help="simulator (default habitat)")
    parser.add_argument("--scenes", help="gridworld: the scenes folder; habitat: scenes_dir (data/scene_datasets)")
    parser.add_argument("--habitat-config", help="habitat config to start from (default benchmark/nav/vln_r2r.yaml)")
    parser.add_argument("--habitat-import", action="append", default=[], metavar="MODULE",
                        help="habitat: import MODULE after habitat, to register its datasets, measures or "
                        "simulators (repeatable; e.g. VLN-CE's habitat_extensions for RxR-VLN-CE-v1)")
    parser.add_argument("--settings", choices=tuple(SETTINGS), default="streamvln",
                        help="habitat: simulator settings (default streamvln: StreamVLN's R2R settings, used for "
                        "RxR too; rxr-habitat: the RxR-Habitat challenge's camera and motion)")
    parser.add_argument("--log-poses", action="store_true",
                        help="habitat: keep each episode's pose log and write the leaderboard files (always on "
                        "for a split without goals)")
    parser.add_argument("--max-steps", type=int, help="habitat: the step limit (default 500, StreamVLN's)")
    parser.add_argument("--dataset-type", default="R2RVLN-v1", help="habitat dataset type (default R2RVLN-v1)")
    parser.add_argument("--sim-config", help="gridworld: YAML with a sim: section (e.g. configs/sim/tiny.yaml)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="gridworld: config overrides, e.g. sim.max_steps=100")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for each reply (default 120)")
    parser.add_argument("--rgb-encoding", choices=("raw", "jpeg", "png"), default="raw",
                        help="how frames travel (default raw: lossless, no Pillow needed)")
    parser.add_argument("--merge", action="store_true", help="merge the rank files in --out and write summary.json")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out holds results of another server model, config, episode file or simulator: "
                             "move them aside to OUT.old-N and start afresh (default: refuse)")
    parser.add_argument("--no-progress", action="store_true", help="no per-episode lines")
    return parser


def _load_episodes(args) -> list:
    path = args.episodes.replace("{split}", args.split)
    episodes = load_episodes(path, gt_path=args.gt, languages=comma_list(args.languages), roles=comma_list(args.roles))
    if args.roles is None:  # RxR's guide annotations only, as VLN-CE's RxR loader by default
        episodes = [e for e in episodes if e.role is None or e.role in DEFAULT_RXR_ROLES]
    episodes = filter_episodes(episodes, comma_list(args.episode_ids), comma_list(args.scene_names))
    if not episodes:
        raise UserError(f"{path}: no episodes (after the --roles / --languages filters; RxR: the guide "
                        "role only unless --roles says otherwise)")
    if len({e.has_goal for e in episodes}) > 1:
        raise UserError(f"{path}: some episodes have goals and some have none; split the file")
    return episodes


def habitat_loadable_copy(path: str, out_dir: str) -> str:
    """habitat-lab's R2RVLN-v1 loader requires `goals` and `reference_path` (attrs validators) and a test split
    has neither: a copy with both set to [] (all else byte-for-byte the same JSON) is what habitat loads."""
    import gzip
    import json

    with gzip.open(path, "rt", encoding="utf-8") as handle:
        data = json.load(handle)
    for raw in data["episodes"]:
        raw.setdefault("goals", [])
        raw.setdefault("reference_path", [])
    copy = os.path.join(out_dir, "habitat_dataset", os.path.basename(path))
    os.makedirs(os.path.dirname(copy), exist_ok=True)
    write_json_atomic(copy, data, compress=True)
    return copy


def make_sim(args, episodes, simulators: Optional[dict] = None):
    """The `--sim` back-end: habitat here, any other name from `simulators` (name -> factory(args, episodes))."""
    scored = all(e.has_goal for e in episodes)
    if args.sim != "habitat":
        return simulators[args.sim](args, episodes)
    path = args.episodes.replace("{split}", args.split)
    if not scored:
        path = habitat_loadable_copy(path, args.out)
    return HabitatAdapter(episodes, path, args.split, args.scenes, args.habitat_config, args.dataset_type, scored,
                          args.max_steps, args.settings, args.habitat_import, args.log_poses)


def _finish_outputs(out_dir: str) -> None:
    for path in write_leaderboard_files(out_dir):
        print(f"leaderboard file: {path}")


def worker_producer(args, info: dict) -> dict:
    """What this worker's results depend on (vlnce.provenance): the server's model and config (its info reply),
    the episode file, the simulator and its settings."""
    settings = {"max_steps": args.max_steps, "habitat_config": args.habitat_config, "sim_config": args.sim_config,
                "set": args.overrides, "dataset_type": args.dataset_type, "settings": args.settings,
                "roles": args.roles, "languages": args.languages}
    return {"policy": info.get("model"), "config": info.get("config"),
            "episodes": file_hash(args.episodes.replace("{split}", args.split)), "simulator": args.sim,
            "settings": settings}


def _run_with_reconnects(args, sim, episodes) -> List[dict]:
    """evaluate() again after a lost connection (it resumes from the results files), up to --reconnect times."""
    from streamvln_jax.client.policy_client import PolicyClient

    records: List[dict] = []
    for attempt in range(args.reconnect + 1):
        try:
            with PolicyClient(args.server, timeout=args.timeout, rgb_encoding=args.rgb_encoding) as client:
                records += evaluate(client, sim, episodes, args.out, args.rank, args.world_size, args.limit,
                                    not args.no_progress, args.retry_failed, worker_producer(args, client.info()),
                                    args.overwrite)
            return records
        except ConnectionError as err:
            left = args.reconnect - attempt
            print(f"[rank {args.rank}] lost the server {args.server} ({err}); "
                  + (f"reconnecting in {args.reconnect_wait:.0f} s ({left} tries left)" if left else "giving up"),
                  file=sys.stderr, flush=True)
            if not left:
                raise UserError(f"the server {args.server} is unreachable; {len(records)} new episodes are "
                                f"in {args.out}; rerun the same command to resume") from None
            time.sleep(args.reconnect_wait)
    return records


def main(argv: Optional[Sequence[str]] = None, simulators: Optional[dict] = None) -> int:
    """The worker; `simulators` adds back-ends to `--sim` (name -> factory(args, episodes) -> adapter). Exit
    codes are every command's (streamvln_jax.errors): a user error prints one line and returns 2."""
    simulators = simulators or {}
    args = build_parser(tuple(simulators)).parse_intermixed_args(argv)
    return run_command(lambda: _work(args, simulators))


def _work(args, simulators: dict) -> int:
    try:
        if args.merge:
            print(format_summary(merge_results(args.out)))
            _finish_outputs(args.out)
            return 0
        if not args.episodes:
            raise UserError("--episodes is required (or --merge)")
        episodes = _load_episodes(args)
        mine = shard_episodes(episodes[: args.limit], args.rank, args.world_size)
    except ValueError as err:
        raise UserError(str(err)) from None
    if not mine:
        print(f"rank {args.rank}: no episodes in this shard")
        return 0
    sim = make_sim(args, mine, simulators)
    try:
        records = _run_with_reconnects(args, sim, episodes)
    finally:
        sim.close()
    failed = sum(1 for r in records if r.get("error"))
    print(f"rank {args.rank}: {len(records)} new episodes: {format_summary(summarize(records))}" if records else
          f"rank {args.rank}: nothing left to do in {args.out}")
    if failed:
        print(f"rank {args.rank}: {failed} episode(s) FAILED, recorded with their reason in {args.out} (rerun "
              "with --retry-failed to try them again)", file=sys.stderr)
    _finish_outputs(args.out)
    return 0

if __name__ == "__main__":
    sys.exit(main())
