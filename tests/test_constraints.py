"""constraints.txt pins every dependency the project declares, and this environment has the pinned versions of
them: the README's tables and the pinned training losses are what these versions print."""

import re
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    return re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9._-]+", requirement).group(0)).lower()


def _declared() -> set[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values() for r in extra)]
    return {_name(r) for r in requirements} - {"streamvln-jax"}


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, sep, version = line.partition("==")
            assert sep and version, f"constraints.txt: {line!r} is not NAME==VERSION"
            assert _name(name) not in pins, f"constraints.txt: {name} pinned twice"
            pins[_name(name)] = version
    return pins


def test_every_declared_dependency_is_pinned():
    missing = _declared() - set(_pins())
    assert not missing, f"constraints.txt has no pin for {sorted(missing)}: run tools/update_constraints.sh"


def test_this_environment_has_the_pinned_versions_of_the_declared_dependencies():
    pins = _pins()
    drifted = {}
    for name in sorted(_declared()):
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue  # an extra this environment did not install
        if installed != pins[name]:
            drifted[name] = (installed, pins[name])
    assert not drifted, (f"installed vs pinned: {drifted}; install with `pip install -c constraints.txt -e '.[test]'` "
                         "or, for a deliberate upgrade, run tools/update_constraints.sh and regenerate the tables")
