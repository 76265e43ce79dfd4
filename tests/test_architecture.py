"""The package's structure: the VLN-CE layer and the client import without JAX; the import graph (read from the AST
of every module, imports inside function bodies included) has no cycle, and every arrow between the packages of
`streamvln_jax` points down the declared layer order; every declared dependency is imported somewhere."""

import ast
import pathlib
import re
import subprocess
import sys
import tomllib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "streamvln_jax"

# Bottom first. A package may import its own modules and those of strictly lower layers, never a sibling or a
# higher one. `testing` (shared fixtures for tests and tools/) sits just below the command line.
LAYERS = [
    {"errors"},
    {"vlnce"},  # VLN-CE file formats, metrics, camera maths, action ids: stdlib + NumPy
    {"client"},  # the JAX-free client and Habitat worker: vlnce and its own protocol only
    {"config"},
    {"text", "model"},
    {"sharding"},  # the mesh and the one rules table from the model's logical axes to it
    {"protocols"},  # the Simulator and Policy interfaces of the rollouts and collection
    {"data", "sim", "convert"},
    {"agent"},
    {"train", "eval", "serve"},
    {"collection"},  # training data from the simulator: the expert, the evaluation's policies and the data format
    {"quickstart", "testing", "nnx"},  # nnx: StreamVLN as a Flax NNX module, the only importer of flax
    {"cli"},
]
# Upward arrows known and not yet removed, (from, to) -> where and why. The layer test fails on any other upward
# arrow, and on an entry here that the code no longer has (delete it then).
PENDING: dict = {}
JAX_FREE = ("errors", "vlnce", "client")
BLOCKED = ("jax", "jaxlib", "flax", "optax", "orbax")
MODULE_NAME = re.compile(r"streamvln_jax(\.[A-Za-z_][A-Za-z0-9_]*)+")


def module_files() -> dict:
    """Dotted module name -> (file, is_package) for every module of streamvln_jax."""
    modules = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        modules[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return modules


def imported_names(tree: ast.AST, module: str, is_package: bool, modules) -> list:
    """(name, line) of every import in the tree, at any depth, relative ones resolved; plus string constants that
    are exactly a module name (importlib.import_module targets, e.g. the command table in cli.py).
    `from pkg import x` names the submodule pkg.x if `modules` has it, else pkg."""
    here = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
            found += [(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base, node.lineno)
                      for alias in node.names]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and MODULE_NAME.fullmatch(node.value):
            found.append((node.value, node.lineno))
    return found


def module_graph() -> dict:
    """module -> {imported module of streamvln_jax: 'file:line'}; `from m import name` is an arrow to m."""
    modules = module_files()
    graph = {}
    for module, (path, is_package) in modules.items():
        arrows = {}
        for name, line in imported_names(ast.parse(path.read_text(), str(path)), module, is_package, modules):
            if name != "streamvln_jax" and not name.startswith("streamvln_jax."):
                continue
            while name not in modules:
                name = name.rpartition(".")[0]
            if name != module:
                arrows.setdefault(name, f"{path.relative_to(ROOT)}:{line}")
        graph[module] = arrows
    return graph


def package_of(module: str) -> str:
    return module.split(".")[1] if "." in module else ""


def find_cycle(graph: dict) -> list:
    """One cycle of the directed graph as a list of nodes (first == last), or [] if it has none."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for succ in graph.get(node, ()):
            if state.get(succ) == "open":
                return stack[stack.index(succ):] + [succ]
            if succ not in state and (cycle := visit(succ)):
                return cycle
        state[node] = "done"
        stack.pop()
        return []

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return []


def test_cycle_finder_and_graph_reader_catch_what_they_should():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    tree = ast.parse("import os\nfrom . import sibling\nfrom ..vlnce.metrics import spl\n"
                     "def f():\n    from streamvln_jax.eval import runner\n"
                     "TABLE = {'x': ('streamvln_jax.sim.cli', 'help')}\n")
    modules = {"streamvln_jax.client.sibling", "streamvln_jax.vlnce.metrics", "streamvln_jax.eval.runner"}
    names = {name for name, _ in imported_names(tree, "streamvln_jax.client.worker", False, modules)}
    assert names == {"os", "streamvln_jax.client.sibling", "streamvln_jax.vlnce.metrics", "streamvln_jax.eval.runner",
                     "streamvln_jax.sim.cli"}


def test_every_module_of_the_package_is_in_the_graph_and_every_package_in_a_layer():
    graph = module_graph()
    assert {"streamvln_jax.vlnce.metrics", "streamvln_jax.client.habitat_worker", "streamvln_jax.cli"} <= set(graph)
    packages = {package_of(m) for m in graph} - {""}
    layered = set().union(*LAYERS)
    assert packages <= layered, f"packages in no layer of LAYERS: {sorted(packages - layered)}"


def test_the_module_import_graph_has_no_cycle():
    graph = module_graph()
    cycle = find_cycle(graph)
    assert not cycle, "import cycle: " + " -> ".join(f"{a} ({graph[a][b]})" for a, b in zip(cycle, cycle[1:]))


def test_packages_import_only_from_lower_layers():
    layer = {package: i for i, packages in enumerate(LAYERS) for package in packages}
    upward, seen = [], set()
    for module, arrows in sorted(module_graph().items()):
        source = package_of(module)
        for target, where in sorted(arrows.items()):
            dest = package_of(target)
            if dest and source != dest and layer.get(dest, 0) >= layer.get(source, len(LAYERS)):
                seen.add((source, dest))
                if (source, dest) not in PENDING:
                    upward.append(f"{where}: {source} (layer {layer[source]}) imports {target} (layer {layer[dest]})")
    assert not upward, "arrows that do not point down the layers:\n" + "\n".join(upward)
    assert not set(PENDING) - seen, f"gone, delete from PENDING: {sorted(set(PENDING) - seen)}"


def test_the_vlnce_layer_and_the_client_import_with_jax_unimportable():
    modules = [m for m in module_graph() if package_of(m) in JAX_FREE]
    code = f"""
import importlib, importlib.abc, sys

class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {BLOCKED!r}:
            raise ImportError(f"{{name}} is blocked in this test")
        return None

sys.meta_path.insert(0, Blocker())
for module in {modules!r}:
    importlib.import_module(module)
try:
    import jax
except ImportError:
    print("blocked")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "blocked"  # the blocker was live while the modules imported
    assert "streamvln_jax.vlnce.metrics" in modules and "streamvln_jax.client.habitat_worker" in modules


def distribution_modules() -> dict:
    """Declared distribution name -> the top-level import names it provides (from the installed metadata)."""
    from importlib import metadata

    provided = metadata.packages_distributions()  # import name -> [distribution names]
    by_dist = {}
    for name, dists in provided.items():
        for dist in dists:
            by_dist.setdefault(dist.lower().replace("_", "-"), set()).add(name)
    return by_dist


PLUGINS_USED_BY_CI = {"pytest-xdist": "pytest -q -n 2"}  # distribution -> the flag .ci/run passes it


def test_every_declared_dependency_is_imported_somewhere():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        declared += extra
    names = {re.match(r"[A-Za-z0-9_.\-]+", spec).group(0).lower().replace("_", "-") for spec in declared}
    names = {n for n in names if n != "streamvln-jax"}
    imported = set()
    for path in [*ROOT.glob("streamvln_jax/**/*.py"), *ROOT.glob("tests/*.py"), *ROOT.glob("tools/*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                imported.add(node.module.split(".")[0])
            elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) in ("importorskip", "import_module")
                  and node.args and isinstance(node.args[0], ast.Constant)):
                imported.add(node.args[0].value.split(".")[0])
    ci = (ROOT / ".ci" / "run").read_text()
    for plugin, flag in PLUGINS_USED_BY_CI.items():  # used through a pytest flag, never imported
        if plugin in names and flag in ci:
            names.discard(plugin)
    provides = distribution_modules()
    unused = []
    for name in sorted(names):
        if name not in provides:
            pytest.fail(f"pyproject.toml declares {name}, which is not installed here")
        if not provides[name] & imported:
            unused.append(f"{name} (imports as {sorted(provides[name])})")
    assert not unused, "declared in pyproject.toml and imported nowhere: " + ", ".join(unused)
