"""The collection log of a trajectory folder: what makes a collection resumable and never lets it rewrite what
is there (see `CollectionLog`)."""

from __future__ import annotations

import os

from streamvln_jax.vlnce.files import fsync_dir, fsync_tree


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

    def plan(self, episodes, videos, settings: dict, defaults: dict) -> list:
        """Indices of the episodes still to collect; a UserError for one that would overwrite something. An
        entry's settings lack what `defaults` fills (settings added to the code since it was written)."""
        from streamvln_jax.errors import UserError
        from streamvln_jax.vlnce.provenance import differences, with_defaults

        indexed = {r.get("video") for r in self.base}
        todo, seen = [], {}
        for index, video in enumerate(videos):
            if video in seen:
                raise UserError(f"episodes {episodes[seen[video]].episode_id} and {episodes[index].episode_id} "
                                f"would both be written to {video}")
            seen[video] = index
            entry = self.entries.get(video)
            if entry is not None:
                if with_defaults(entry["settings"], defaults) != with_defaults(settings, defaults):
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
            fsync_tree(staged)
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
        from streamvln_jax.vlnce.files import append_line

        with open(self.path, "a", encoding="utf-8") as f:
            append_line(f, line, ensure_ascii=False)

    def records(self) -> list:
        """annotations.json: the kept records, then the written ones in log order."""
        return self.base + [e["record"] for e in self.entries.values() if e["written"]]
