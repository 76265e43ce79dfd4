"""Collect oracle or DAgger trajectories in the StreamVLN trajectory format, with depth and poses.

    streamvln-jax collect --episodes PATH --out DIR [--scenes DIR] [--policy oracle|CHECKPOINT --beta B]
                          [--noise P] [--seed S] [--config YAML] [key=value ...]

Writes DIR/annotations.json + DIR/images/<scene>_<dataset>_<id:06d>/{rgb/NNN.jpg, depth/NNN.png, poses.npy}
(docs/data_format.md), which the training pipeline reads unchanged. Frames are rendered at the config's
sim.height x sim.width (configs/tiny.yaml: 112x112; `sim.height=480 sim.width=640` gives the release's 640x480).
`--noise P` (DART-style perturbations): with probability P before each later turn, one random action (FORWARD,
LEFT or RIGHT) is executed four times and not recorded, so the next frame shows an off-path or wall-facing state
and the recorded chunk is the expert's recovery from it.

Collection is incremental: each finished trajectory is indexed at once in DIR/collect_log.jsonl, and
annotations.json is rewritten from it atomically (see INDEX_COST), so a killed run loses only the episode in
progress, and rerunning the same command continues where it stopped. A rerun into an existing folder extends
it and never rewrites what is there (CollectionLog). DIR/provenance.json names what produced the folder: a run
with another policy, settings or episode file is refused (--overwrite moves the old folder aside), and so is a
second collection into a folder being written (collect.lock).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

from streamvln_jax.eval.cli import DEFAULT_CONFIG, default_scenes_dir
from streamvln_jax.vlnce.files import fsync_dir

# annotations.json is rewritten after a trajectory unless the last rewrite took over 1/INDEX_COST of the time
# since: every trajectory for small folders, rewrites at most ~5% of the run for large ones (about 0.3 s for
# 10,000 records). The collection log, appended per trajectory, is what resuming reads.
INDEX_COST = 20
MAX_ACTIONS = 498  # docs/streamvln_facts.md, "Trajectory data": the generator skips episodes with more actions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", required=True, help="episode file (R2R-CE json.gz)")
    parser.add_argument("--out", required=True, help="trajectory folder to write (annotations.json + images/)")
    parser.add_argument("--scenes", default=None, help="scene folder (default: beside the episodes folder)")
    parser.add_argument("--policy", default="oracle", help="'oracle' (expert only) or a checkpoint folder (DAgger)")
    parser.add_argument("--beta", type=float, default=0.5,
                        help="DAgger: probability that the expert drives a 4-action chunk (the policy drives "
                             "with 1-beta); ignored for --policy oracle")
    parser.add_argument("--noise", type=float, default=0.0,
                        help="probability that an unrecorded random action x4 precedes a turn (the expert recovers)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the beta and noise draws")
    parser.add_argument("--dataset", default="gridworld", help="dataset name in the video folder names")
    parser.add_argument("--config", default=None, help=f"YAML config (default {DEFAULT_CONFIG})")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    parser.add_argument("--limit", type=int, default=None, help="only the first N episodes")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out holds another policy's or settings' (or episode file's) trajectories: move "
                             "them aside to OUT.old-N and start afresh (default: refuse)")
    parser.add_argument("--no-progress", action="store_true")


@dataclasses.dataclass
class CollectStats:
    written: int = 0
    skipped_long: int = 0  # over MAX_ACTIONS, or the expert never stopped within the step limit
    already_done: int = 0  # in the folder's collection log or annotations.json before this run (not redone)
    kept: int = 0  # of those, records of annotations.json that no collection log holds (kept as they are)
    policy_chunks: int = 0
    expert_chunks: int = 0
    noise_chunks: int = 0  # unrecorded random perturbations (--noise)


class _Stepper:
    """Jitted reset / step / waypoint oracle (docs/streamvln_facts.md, "Oracle follower": reference_path[k] at
    radius 0.5, 0.25 at the last point) for one episode at a time. The jitted functions are module-level, so a
    second collection in the same process does not compile again."""

    def __init__(self, env):
        self.env = env
        jitted = _jitted()
        self.reset = jitted["reset"]
        self.step = jitted["step"]
        self.expert = lambda s, e, st, o: jitted["expert"](env, s, e, st, o, "waypoint")
        self.pose = lambda st: jitted["pose"](st.position, st.yaw, env.camera_height)


_JITTED: dict = {}


def _jitted() -> dict:
    if not _JITTED:
        import jax

        from streamvln_jax.sim import core, geometry, oracle

        _JITTED.update(reset=jax.jit(core.reset, static_argnums=0), step=jax.jit(core.step, static_argnums=0),
                       expert=jax.jit(oracle.oracle_action, static_argnums=(0, 5)),
                       pose=jax.jit(geometry.camera_to_world, static_argnums=2))
    return _JITTED


NOISE_ACTIONS = (1, 2, 3)  # FORWARD, LEFT, RIGHT: a perturbation repeats one 4 times (1 m ahead or a 60 degree turn)


def collect_episode(stepper, scene, arrays, episode, agent=None, beta: float = 1.0, rng=None, stats=None,
                    noise: float = 0.0):
    """One trajectory: (rgb list, depth metres list, poses [L,4,4], stored actions [-1, l_0 .. l_{L-2}]) or None
    when the expert does not STOP within the step limit or needs more than MAX_ACTIONS actions.

    Every step is labelled with the expert's action; a chunk is driven by the policy with probability 1-beta,
    except that the policy's STOP (or no action) is replaced by the expert's action, and the episode ends when
    the expert says STOP, so the final (unstored) STOP is the expert's (docs/streamvln_facts.md, "Trajectory data").
    With probability `noise`, before each turn but the first, one random action of NOISE_ACTIONS is executed four
    times and not recorded: every stored label is still the expert's action at its frame, and the chunk after a
    perturbation is the expert's recovery (recording the perturbation would label its unseen in-chunk states)."""
    import numpy as np

    from streamvln_jax.sim import core, oracle

    env = stepper.env
    state, obs = stepper.reset(env, scene, arrays)
    ostate = oracle.init_oracle_state(arrays)
    agent_state = agent.reset([episode.instruction]) if agent is not None else None
    rgb, depth, poses, labels = [], [], [], []
    chunk = None
    for t in range(env.max_steps):
        if t and t % 4 == 0 and noise > 0 and rng.random() < noise:
            action = NOISE_ACTIONS[rng.integers(len(NOISE_ACTIONS))]
            for _ in range(4):
                state, obs, _ = stepper.step(env, scene, arrays, state, action)
            if stats is not None:
                stats.noise_chunks += 1
        rgb.append(np.asarray(obs["rgb"]))
        depth.append(core.depth_metres(env, np.asarray(obs["depth"], np.float32)[..., 0]))
        poses.append(np.asarray(stepper.pose(state), np.float32))
        if t % 4 == 0:
            expert_drives = agent is None or rng.random() < beta
            if agent is not None:  # the agent sees every turn's frame, so its streaming context stays whole
                agent_state, chunk = agent.act(agent_state, rgb[-1][None], *agent_geometry(agent, env, depth, poses))
                chunk = chunk[0]
            if stats is not None:
                stats.expert_chunks += int(expert_drives)
                stats.policy_chunks += int(not expert_drives)
        label, ostate = stepper.expert(scene, arrays, state, ostate)
        label = int(label)
        if label == 0:
            if len(labels) + 1 > MAX_ACTIONS:
                return None
            return rgb, depth, np.stack(poses), [-1] + labels
        labels.append(label)
        action = label if expert_drives else int(chunk[t % 4])
        if action <= 0:
            action = label
        state, obs, _ = stepper.step(env, scene, arrays, state, action)
    return None


def agent_geometry(agent, env, depth: list, poses: list) -> tuple:
    """(depth [1, H, W] metres, pose [1, 4, 4], intrinsics [1, 4, 4]) of the latest frame for an agent that prunes
    by voxels (agent.pruning != "none"), else () (docs/streamvln_facts.md, "Camera, pose and intrinsics": float32)."""
    if agent.static.agent.pruning == "none":
        return ()
    from streamvln_jax.sim.geometry import intrinsics_matrix

    return depth[-1][None], poses[-1][None], intrinsics_matrix(env)[None]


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
    claim(out_dir, collection_producer(policy, settings, episodes_file), _holds_collection, overwrite)
    with FolderLock(os.path.join(out_dir, LOCK)).acquire_or_raise(out_dir):
        return _collect(episodes, scenes_dir, out_dir, config, settings, policy, beta, seed, dataset, progress,
                        noise)


LOCK = "collect.lock"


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
    from streamvln_jax.eval.rollout import SceneStore
    from streamvln_jax.sim import core

    videos = [video_name(e.scene_name, dataset, _record_id(e, i)) for i, e in enumerate(episodes)]
    log = CollectionLog(out_dir)
    todo = log.plan(episodes, videos, settings)  # checks every episode before anything is written
    log.begin()
    stats = CollectStats(already_done=len(episodes) - len(todo), kept=log.kept)
    if todo:
        agent = None
        if policy != "oracle":
            from streamvln_jax.eval.runner import build_policy

            agent = build_policy(policy, config, 1).jitted.agent
        env = core.EnvParams.from_config(config.sim, render=True)
        store = SceneStore(scenes_dir, [episodes[i].scene_id for i in todo], env.agent_radius)
        stepper = _Stepper(env)
        index_due = 0.0  # monotonic time after which annotations.json is rewritten
        for index in tqdm(todo, desc="collect", unit="episode", disable=not progress):
            episode, video = episodes[index], videos[index]
            scene = core.to_device(store[episode.scene_id])
            arrays = core.to_device(store.episode_arrays(episode, waypoint_fields=True))
            rng = np.random.default_rng([seed, _episode_key(episode)])  # a resumed run draws what a whole run does
            result = collect_episode(stepper, scene, arrays, episode, agent, beta, rng, stats, noise)
            if result is None:
                stats.skipped_long += 1
                log.add(episode, video, settings, None)
                continue
            rgb, depth, poses, actions = result
            record = write_episode(log.staging(), _record_id(episode, index), video, rgb, actions,
                                   [episode.instruction], depth, poses)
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


class CollectionLog:
    """The collection log of one trajectory folder: `collect_log.jsonl`, one JSON line per finished episode
    (written with its annotation record, or skipped), appended and fsynced when the episode is done. It is the
    commit point: a trajectory's frames are written to `.collect_partial/` and moved into place before its line
    is appended (the move announced by a `moving` line first: a video folder the log does not know is never
    ours to replace), and annotations.json is rebuilt from the records (atomically), so a kill at any moment
    loses at most the episode in progress and leaves annotations.json listing only complete trajectories. The
    next run drops a torn last line (a kill mid-append) and brings a lagging annotations.json up to the log."""

    NAME = "collect_log.jsonl"
    PARTIAL = ".collect_partial"

    def __init__(self, folder: str):
        from streamvln_jax.data.trajectories import ANNOTATIONS

        self.folder = folder
        self.path = os.path.join(folder, self.NAME)
        self.entries: dict = {}  # video -> log line of a finished episode
        self.moving: set = set()  # videos this log announced moving into place (a kill may have left them there)
        existed = os.path.isfile(self.path)
        os.makedirs(folder, exist_ok=True)
        if existed:
            self._read()
        # annotations.json records this log does not hold (a folder collected before logs, or by other tools):
        # kept first and untouched; their videos are never collected again.
        self.base = [r for r in self._annotations(os.path.join(folder, ANNOTATIONS))
                     if r.get("video") not in self.entries]
        self.kept = 0

    def begin(self) -> None:
        """After `plan` accepted the folder: creates the log, clears trajectories killed mid-write and repairs an
        index that lags the log."""
        with open(self.path, "a", encoding="utf-8"):
            pass
        partial = os.path.join(self.folder, self.PARTIAL)
        if os.path.isdir(partial):
            import shutil

            shutil.rmtree(partial)  # trajectories killed mid-write: never indexed, collected again
        if self.entries and self.records():
            from streamvln_jax.data.trajectories import write_annotations

            write_annotations(self.folder, self.records())  # a kill between a log line and the index rewrite

    def _read(self) -> None:
        import json

        from streamvln_jax.errors import UserError

        with open(self.path, "rb") as f:
            data = f.read()
        end = data.rfind(b"\n") + 1
        if end < len(data):  # a line cut short by a kill: its episode was not indexed; collect it again
            with open(self.path, "r+b") as f:
                f.truncate(end)
        for number, line in enumerate(data[:end].splitlines(), start=1):
            try:
                entry = json.loads(line)
                if entry.get("moving"):
                    self.moving.add(entry["video"])
                else:
                    self.entries[entry["video"]] = entry
            except (ValueError, KeyError, TypeError) as err:
                raise UserError(f"{self.path}:{number}: unreadable log line ({err}); the folder's index is "
                                f"annotations.json, move the log away to start a new one") from None

    @staticmethod
    def _annotations(path: str) -> list:
        import json

        from streamvln_jax.errors import UserError

        if not os.path.isfile(path):
            return []
        try:
            with open(path, encoding="utf-8") as f:
                records = json.load(f)
        except (OSError, ValueError) as err:
            raise UserError(f"{path}: unreadable ({err}); refusing to collect over it") from None
        if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
            raise UserError(f"{path}: not a list of records; refusing to collect over it")
        return records

    def plan(self, episodes, videos, settings: dict) -> list:
        """Indices of the episodes still to collect; a UserError for one that would overwrite something."""
        from streamvln_jax.errors import UserError

        indexed = {r.get("video") for r in self.base}
        todo, seen = [], {}
        for index, video in enumerate(videos):
            if video in seen:
                raise UserError(f"episodes {episodes[seen[video]].episode_id} and {episodes[index].episode_id} "
                                f"would both be written to {video}")
            seen[video] = index
            entry = self.entries.get(video)
            if entry is not None:
                if entry["settings"] != settings:
                    from streamvln_jax.vlnce.provenance import differences

                    raise UserError(f"{self.path}: {video} was collected with other settings: "
                                    f"{differences(entry['settings'], settings)}; collect into another --out, or use "
                                    "another --dataset (it names the videos)")
                continue
            if video in indexed:
                self.kept += 1
                continue
            if video not in self.moving and os.path.exists(os.path.join(self.folder, video)):
                raise UserError(f"{os.path.join(self.folder, video)} exists but no annotations.json record or "
                                f"collection log in {self.folder} knows it; refusing to overwrite it")
            todo.append(index)
        return todo

    def finish(self) -> None:
        """Removes the (now empty) staging folder."""
        import shutil

        shutil.rmtree(os.path.join(self.folder, self.PARTIAL), ignore_errors=True)

    def staging(self) -> str:
        """The folder to write a trajectory into (as into the trajectory folder); `add` moves it into place."""
        partial = os.path.join(self.folder, self.PARTIAL)
        os.makedirs(partial, exist_ok=True)
        return partial

    def add(self, episode, video: str, settings: dict, record) -> None:
        """Logs a finished episode (record None: skipped); a written one's staged frames move into place first."""
        if record is not None:
            final = os.path.join(self.folder, video)
            staged = os.path.join(self.folder, self.PARTIAL, video)
            _fsync_tree(staged)
            self._append({"video": video, "moving": True})  # so a kill after the move leaves a folder known as ours
            if os.path.exists(final):  # moved in by a run killed before its log line: not indexed, ours
                import shutil

                shutil.rmtree(final)
            os.makedirs(os.path.dirname(final), exist_ok=True)
            os.replace(staged, final)
            fsync_dir(os.path.dirname(final))
        entry = {"video": video, "episode_id": episode.episode_id, "scene_id": episode.scene_id,
                 "written": record is not None, "record": record, "settings": settings}
        self._append(entry)
        self.entries[video] = entry

    def _append(self, line: dict) -> None:
        import json

        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(line, ensure_ascii=False) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def records(self) -> list:
        """annotations.json: the kept records, then the written ones in log order."""
        return self.base + [e["record"] for e in self.entries.values() if e["written"]]


def _fsync_tree(path: str) -> None:
    """Flushes a trajectory's files and folders to disk before the log line that indexes them."""
    for root, _, files in os.walk(path):
        for name in files:
            with open(os.path.join(root, name), "rb") as f:
                os.fsync(f.fileno())
        fsync_dir(root)


def run(args) -> int:
    from streamvln_jax.config import load_config
    from streamvln_jax.errors import UserError
    from streamvln_jax.vlnce.episodes import load_episodes

    config = load_config(args.config or DEFAULT_CONFIG, args.overrides)
    episodes = load_episodes(args.episodes)[: args.limit]
    scenes_dir = args.scenes or default_scenes_dir(args.episodes)
    if not os.path.isdir(scenes_dir):
        raise UserError(f"--scenes {scenes_dir}: scene folder not found")
    beta = 1.0 if args.policy == "oracle" else args.beta
    stats = collect(episodes, scenes_dir, args.out, config, args.policy, beta, args.seed, args.dataset,
                    progress=not args.no_progress, noise=args.noise, episodes_file=args.episodes,
                    overwrite=args.overwrite)
    print(f"wrote {stats.written} trajectories to {args.out} (skipped {stats.skipped_long} over {MAX_ACTIONS} "
          f"actions or without STOP; {stats.already_done} already there; chunks: expert {stats.expert_chunks}, "
          f"policy {stats.policy_chunks}, noise {stats.noise_chunks})")
    return 0
