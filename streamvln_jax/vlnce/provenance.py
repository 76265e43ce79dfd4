"""What produced a results folder (stdlib only, Python >= 3.9): `provenance.json` beside the results.

A producer is a dict of identities: the policy (a checkpoint path, `oracle`, `random`, or a server's model), the
hash of a checkpoint's params manifest, the run's result-relevant settings (a section, compared key by key), the
hash of the episode file, ... Every run into a folder claims it with its producer first: a folder claimed by
another producer (or one holding results that no provenance file explains) is refused, naming both, unless the
run was asked to `overwrite`, which moves the old contents aside to `<folder>.old-<n>` (never deletes them). The code version is
recorded with every run that wrote to the folder (`code_versions`), not compared: resuming after an update of the
code is allowed, and visible.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from typing import Dict, Optional

from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.files import FolderLock, write_json_atomic

PROVENANCE = "provenance.json"
HASH_CHARS = 16  # hex digits kept of a sha256: enough to tell runs apart, short enough to read in a message
CHUNK = 1 << 20


def file_hash(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(CHUNK), b""):
            digest.update(block)
    return digest.hexdigest()[:HASH_CHARS]


def json_hash(value) -> str:
    """A hash of a JSON-able value, independent of key order."""
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:HASH_CHARS]


def checkpoint_hash(folder: str) -> str:
    """A hash of a checkpoint's identity without reading its weights: model.yaml and every file of params/ except
    the data blobs under `d/` folders (orbax's manifests name those blobs, so another save changes the hash)."""
    digest = hashlib.sha256()
    paths = [os.path.join(folder, "model.yaml")]
    for root, dirs, files in os.walk(os.path.join(folder, "params")):
        dirs[:] = sorted(d for d in dirs if d != "d")
        paths += [os.path.join(root, name) for name in sorted(files)]
    for path in paths:
        if os.path.isfile(path):
            digest.update(os.path.relpath(path, folder).encode() + b"\0")
            with open(path, "rb") as handle:
                digest.update(handle.read())
    return digest.hexdigest()[:HASH_CHARS]


def code_version() -> str:
    """The package version, plus the git commit when the package runs from a git checkout."""
    from streamvln_jax import __version__

    here = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "-C", here, "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"{__version__}+g{commit}" if commit else __version__


def describe(producer: Dict) -> str:
    """One line: each identity, a section (a dict, e.g. the config) by its hash."""
    return ", ".join(f"{k} {json_hash(v) if isinstance(v, dict) else v}" for k, v in producer.items())


def differences(old: Dict, new: Dict, prefix: str = "") -> str:
    """The keys (dotted into sections) whose values differ, each with both values."""
    out = []
    for key in dict.fromkeys([*old, *new]):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [d for d in [differences(a, b, f"{prefix}{key}.")] if d]
        elif a != b:
            out.append(f"{prefix}{key} ({a} there, {b} now)")
    return ", ".join(out)


def read_provenance(folder: str) -> Optional[Dict]:
    path = os.path.join(folder, PROVENANCE)
    if not os.path.isfile(path):
        return None
    try:
        with open(path, encoding="utf-8") as handle:
            data = json.load(handle)
        if isinstance(data, dict) and isinstance(data.get("producer"), dict):
            return data
    except (OSError, ValueError):
        pass
    raise UserError(f"{path}: unreadable provenance file; move the folder aside or pass --overwrite")


def move_aside(folder: str) -> str:
    """Renames `folder` to the first free `<folder>.old-<n>` and returns that name."""
    n = 1
    while os.path.exists(f"{folder.rstrip(os.sep)}.old-{n}"):
        n += 1
    target = f"{folder.rstrip(os.sep)}.old-{n}"
    os.rename(folder, target)
    return target


def with_defaults(recorded: Dict, defaults: Dict) -> Dict:
    """`recorded` with every key it lacks (at any depth) taken from `defaults`: a setting added to the code since
    the record was written is the default the recorded run used. Records are compared with both sides filled."""
    out = dict(recorded)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(out[key], dict) and isinstance(value, dict):
            out[key] = with_defaults(out[key], value)
    return out


def claim(folder: str, producer: Dict, holds_results, overwrite: bool = False, flag: str = "--overwrite",
          defaults: Optional[Dict] = None) -> Dict:
    """Claims `folder` for `producer` (see the module docstring) and returns its provenance record.
    `holds_results(folder)` says whether the folder already has results (a folder without provenance but with
    results is another producer's). With `overwrite`, a folder of another producer is moved aside first.
    `defaults` (shaped like `producer`) fills what a record written by an older version of the code lacks."""
    lock = FolderLock(os.path.join(folder.rstrip(os.sep) + ".provenance.lock"))
    lock.acquire(blocking=True)  # ranks starting together: one checks and writes at a time
    try:
        record = read_provenance(folder) if os.path.isdir(folder) else None
        theirs = with_defaults(record["producer"], defaults or {}) if record else None
        if theirs != with_defaults(producer, defaults or {}) and (record is not None or (os.path.isdir(folder) and holds_results(folder))):
            if not overwrite:
                what = (f"the results of another run (policy {theirs.get('policy')}); this run differs in "
                        f"{differences(theirs, producer)}"
                        if theirs else f"results without a provenance file (an unknown producer); this run is "
                        f"{describe(producer)}")
                raise UserError(f"{folder} holds {what}. Write to another --out, or pass {flag} to move the old "
                                f"results aside (to {folder.rstrip(os.sep)}.old-N)")
            _refuse_if_written(folder)
            print(f"{flag}: moved the old results of {folder} to {move_aside(folder)}")
            record = None
        record = record or {"producer": producer, "code_versions": []}
        version = code_version()
        if version not in record["code_versions"]:
            record["code_versions"].append(version)
            os.makedirs(folder, exist_ok=True)
            write_json_atomic(os.path.join(folder, PROVENANCE), record, indent=1)
        return record
    finally:
        lock.release()


def _refuse_if_written(folder: str) -> None:
    """A UserError if a writer holds a lock of `folder` (its files must not move under it)."""
    for name in sorted(os.listdir(folder)):
        if name.endswith(".lock"):
            FolderLock(os.path.join(folder, name)).acquire_or_raise(folder).release()
