"""Score R2R-CE / RxR-CE episodes in Habitat through the policy server, without JAX.

    python -m streamvln_jax.client.habitat_worker --episodes data/r2r/val_unseen/val_unseen.json.gz \\
        --server ws://gpu-box:8000 --out results/r2r --rank 0 --world-size 4
    python -m streamvln_jax.client.habitat_worker --merge --out results/r2r

Runs under habitat's Python (3.9, conda) with NumPy, msgpack and websockets; habitat is imported only inside the
Habitat env factory. Each episode streams as the official loop does (docs/streamvln_facts.md, "Streaming inference"):
the instruction at open/reset, then RGB + depth + pose each time the action queue is empty, the returned actions
executed one by one until STOP or the step limit. Metrics come from streamvln_jax.vlnce.metrics (nDTW from the `_gt`
files); the results JSONL has the records and file names of `streamvln-jax eval`, and a rerun skips the episodes done.
`python -m streamvln_jax.sim.worker --scenes DIR` runs this loop over GridWorld-CE instead (that path imports JAX and
lives in `sim`, above this package), which is how it is tested; `main(simulators=...)` takes such back-ends.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import List, Optional, Sequence

import numpy as np

from streamvln_jax.vlnce.actions import STOP
from streamvln_jax.vlnce.camera import camera_to_world, pinhole
from streamvln_jax.vlnce.episodes import filter_episodes, load_episodes
from streamvln_jax.vlnce.metrics import episode_metrics, format_summary, summarize
from streamvln_jax.vlnce.provenance import file_hash
from streamvln_jax.vlnce.results import (RESULTS, SUMMARY, ResultWriter, claim_results, done_keys,  # noqa: F401
                                        episode_key, merge_results, read_results, results_path, shard_episodes)
from streamvln_jax.vlnce.submission import SUBMISSION, path_entry, write_submission  # noqa: F401


# docs/streamvln_facts.md, "Habitat settings": StreamVLN's R2R-CE settings (config/vln_r2r.yaml on habitat-lab 0.2.4).
HABITAT_SETTINGS = {
    "width": 640, "height": 480, "hfov": 79.0, "forward_step_size": 0.25, "turn_angle": 15,
    "max_episode_steps": 500, "success_distance": 3.0, "allow_sliding": True, "camera_height": 1.25,
    "min_depth": 0.0, "max_depth": 10.0,
}


# ----------------------------------------------------------------------------------------------------------------
# Simulators: reset(episode) -> obs, step(action) -> obs, episode_over, frame(obs), finish(actions) -> metrics


DEFAULT_HABITAT_CONFIG = "benchmark/nav/vln_r2r.yaml"


class HabitatAdapter:
    """habitat.Env with StreamVLN's settings (written against habitat-lab 0.2.4; docs/habitat_evaluation.md lists
    every call). Positions and distance_to_goal are logged after reset and every step and scored with
    streamvln_jax.vlnce.metrics (the same code as the JAX runner). With `scored=False` (a split without goals)
    habitat's measurements are switched off and the logged path is the leaderboard submission instead."""

    def __init__(self, episodes, episodes_path: str, split: str, scenes_dir: Optional[str],
                 config_path: Optional[str], dataset_type: str, scored: bool = True,
                 max_steps: Optional[int] = None):
        try:
            import habitat  # noqa: F401  (only here: the worker's other paths never need it)
            from habitat.config import read_write
            from habitat.config.default import get_config
        except ImportError as err:
            raise SystemExit(f"error: --sim habitat needs habitat-lab 0.2.4 and habitat-sim 0.2.4 in this Python "
                             f"({err}); see docs/habitat_evaluation.md") from None
        config = get_config(config_path or DEFAULT_HABITAT_CONFIG)
        s = HABITAT_SETTINGS
        with read_write(config):
            hab = config.habitat
            hab.environment.max_episode_steps = max_steps or s["max_episode_steps"]
            hab.environment.iterator_options.shuffle = False
            hab.environment.iterator_options.max_scene_repeat_steps = 50000
            hab.simulator.forward_step_size = s["forward_step_size"]
            hab.simulator.turn_angle = s["turn_angle"]
            hab.simulator.habitat_sim_v0.allow_sliding = s["allow_sliding"]
            sensors = hab.simulator.agents.main_agent.sim_sensors
            for name in ("rgb_sensor", "depth_sensor"):
                sensor = sensors[name]
                sensor.width, sensor.height, sensor.hfov = s["width"], s["height"], s["hfov"]
                sensor.position = [0.0, s["camera_height"], 0.0]
            sensors.depth_sensor.min_depth = s["min_depth"]
            sensors.depth_sensor.max_depth = s["max_depth"]
            sensors.depth_sensor.normalize_depth = True
            if scored:
                hab.task.measurements.success.success_distance = s["success_distance"]
            else:
                hab.task.measurements = {}  # distance_to_goal and the rest need goals, which this split has not
            hab.dataset.type = dataset_type
            hab.dataset.split = split
            hab.dataset.data_path = episodes_path
            if scenes_dir:
                hab.dataset.scenes_dir = scenes_dir
        self.env = habitat.Env(config=config)
        self.scored = scored
        self._by_id = {str(e.episode_id): e for e in self.env.episodes}
        missing = [e.episode_id for e in episodes if e.episode_id not in self._by_id]
        if missing:
            self.env.close()
            raise SystemExit(f"error: {len(missing)} episode(s) (e.g. {missing[0]!r}) are not in habitat's "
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
        s = HABITAT_SETTINGS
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
                               episode.gt_locations, HABITAT_SETTINGS["success_distance"])

    def path(self) -> Optional[List[dict]]:
        """The submission entries of the episode (start pose, then one per step); None when scored."""
        return None if self.scored else list(self._path)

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
    record = {"scene_id": episode.scene_id, "episode_id": episode.episode_id,
              "trajectory_id": episode.trajectory_id, "metrics": sim.finish(actions, episode),
              "steps": len(actions), "actions": actions,
              "server_ms_mean": float(np.mean(server_ms)) if server_ms else math.nan}
    if getattr(client, "instruction_truncated", False):
        record["instruction_truncated"] = True
    path = getattr(sim, "path", lambda: None)()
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
    return (f"{head}: steps {record['steps']} success {m['success']:.0f} spl {m['spl']:.3f} "
            f"ne {m['distance_to_goal']:.2f}{flags} ({seconds:.0f} s)")


def evaluate(client, sim, episodes: Sequence, out_dir: str, rank: int = 0, world_size: int = 1,
             max_episodes: Optional[int] = None, progress: bool = True, retry_failed: bool = False,
             producer: Optional[dict] = None, overwrite: bool = False) -> List[dict]:
    """This rank's share of `episodes` (its first `max_episodes`), skipping those already in the results files
    (resume; failed ones too unless `retry_failed`); appends to the rank's results file and returns the new
    records. An episode that fails (a server error reply, a timeout, a simulator exception) is recorded with its
    reason and the rank goes on; a lost connection propagates (nothing recorded: the rerun redoes it).
    With a `producer` (worker_producer), the folder is claimed for it first (vlnce.provenance)."""
    mine = shard_episodes(episodes, rank, world_size)[:max_episodes]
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
    parser.add_argument("--roles", help="RxR roles, comma-separated (default: all in the file)")
    parser.add_argument("--languages", help="RxR languages to keep, comma-separated (e.g. en-US,en-IN)")
    parser.add_argument("--max-episodes", type=int, help="only the first N episodes of this rank (smoke tests)")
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
    parser.add_argument("--max-steps", type=int, help="habitat: the step limit (default 500, StreamVLN's)")
    parser.add_argument("--dataset-type", default="R2RVLN-v1", help="habitat dataset type (default R2RVLN-v1)")
    parser.add_argument("--sim-config", help="gridworld: YAML with a sim: section (e.g. configs/sim/tiny.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="gridworld: config override, e.g. --set sim.max_steps=100 (repeatable)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for each reply (default 120)")
    parser.add_argument("--rgb-encoding", choices=("raw", "jpeg", "png"), default="raw",
                        help="how frames travel (default raw: lossless, no Pillow needed)")
    parser.add_argument("--merge", action="store_true", help="merge the rank files in --out and write summary.json")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out holds results of another server model, config, episode file or simulator: "
                             "move them aside to OUT.old-N and start afresh (default: refuse)")
    parser.add_argument("--quiet", action="store_true", help="no per-episode lines")
    return parser


def _csv(value: Optional[str]) -> Optional[List[str]]:
    return [v for v in value.split(",") if v] if value else None


def _load_episodes(args) -> list:
    path = args.episodes.replace("{split}", args.split)
    episodes = load_episodes(path, gt_path=args.gt, languages=_csv(args.languages), roles=_csv(args.roles))
    episodes = filter_episodes(episodes, _csv(args.episode_ids), _csv(args.scene_names))
    if not episodes:
        raise SystemExit(f"error: {path}: no episodes (after the --roles / --languages filters)")
    if len({e.has_goal for e in episodes}) > 1:
        raise SystemExit(f"error: {path}: some episodes have goals and some have none; split the file")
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
    with gzip.open(copy + ".tmp", "wt", encoding="utf-8") as handle:
        json.dump(data, handle)
    os.replace(copy + ".tmp", copy)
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
                          args.max_steps)


def _finish_outputs(out_dir: str) -> None:
    if any("path" in r for r in read_results(out_dir)):
        print(f"leaderboard submission: {write_submission(out_dir)}")


def worker_producer(args, info: dict) -> dict:
    """What this worker's results depend on (vlnce.provenance): the server's model and config (its info reply),
    the episode file, the simulator and its settings."""
    settings = {"max_steps": args.max_steps, "habitat_config": args.habitat_config, "sim_config": args.sim_config,
                "set": args.set, "dataset_type": args.dataset_type}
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
                records += evaluate(client, sim, episodes, args.out, args.rank, args.world_size, args.max_episodes,
                                    not args.quiet, args.retry_failed, worker_producer(args, client.info()),
                                    args.overwrite)
            return records
        except ConnectionError as err:
            left = args.reconnect - attempt
            print(f"[rank {args.rank}] lost the server {args.server} ({err}); "
                  + (f"reconnecting in {args.reconnect_wait:.0f} s ({left} tries left)" if left else "giving up"),
                  file=sys.stderr, flush=True)
            if not left:
                raise SystemExit(f"error: the server {args.server} is unreachable; {len(records)} new episodes are "
                                 f"in {args.out}; rerun the same command to resume") from None
            time.sleep(args.reconnect_wait)
    return records


def main(argv: Optional[Sequence[str]] = None, simulators: Optional[dict] = None) -> int:
    """The worker; `simulators` adds back-ends to `--sim` (name -> factory(args, episodes) -> adapter)."""
    from streamvln_jax.errors import UserError

    simulators = simulators or {}
    args = build_parser(tuple(simulators)).parse_args(argv)
    try:
        if args.merge:
            print(format_summary(merge_results(args.out)))
            _finish_outputs(args.out)
            return 0
        if not args.episodes:
            raise SystemExit("error: --episodes is required (or --merge)")
        episodes = _load_episodes(args)
        mine = shard_episodes(episodes, args.rank, args.world_size)[: args.max_episodes]
    except (UserError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None
    if not mine:
        print(f"rank {args.rank}: no episodes in this shard")
        return 0
    try:
        sim = make_sim(args, mine, simulators)
    except UserError as err:
        raise SystemExit(f"error: {err}") from None
    try:
        records = _run_with_reconnects(args, sim, episodes)
    except UserError as err:
        raise SystemExit(f"error: {err}") from None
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
