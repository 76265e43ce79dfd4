"""Import-time stand-ins for `habitat_sim` and `magnum`, which habitat-lab 0.2.4 imports unconditionally.

habitat-sim (and magnum, which comes with it) installs only from conda, so it cannot be in CI's Python 3.9 venv.
What `import habitat` needs of them is names: base classes (`class HabitatSim(habitat_sim.Simulator, ...)`),
annotations, class attributes such as `habitat_sim.SensorType.COLOR` and default arguments such as
`mn.Vector3(...)`. Every name here is a placeholder class that answers any attribute with another placeholder,
and any submodule import (`import habitat_sim.nav`) with a module of placeholders. Each attribute lookup and
each call is appended to `TOUCHED`, so a test can prove that the VLN path (habitat.Env, the VLN-v0 task, its
measures and the stub simulator) never uses one at run time.
"""

import abc
import importlib.abc
import importlib.machinery
import sys
import types

ROOTS = ("habitat_sim", "magnum")
TOUCHED = []  # (qualified name, "attribute" | "call"), in order


class _PlaceholderMeta(abc.ABCMeta):
    """The metaclass of every placeholder: unknown attributes are further placeholders (cached so that one
    name is one object), calls make placeholder instances. ABCMeta so that habitat's ABC bases combine."""

    def __getattr__(cls, name):
        if name.startswith("__"):
            raise AttributeError(name)
        TOUCHED.append((f"{cls.__qualname__}.{name}", "attribute"))
        return _child(cls.__dict__["_children"], f"{cls.__qualname__}.{name}")

    def __call__(cls, *args, **kwargs):
        TOUCHED.append((cls.__qualname__, "call"))
        return super().__call__()


def _child(cache: dict, qualname: str):
    if qualname not in cache:
        cache[qualname] = _PlaceholderMeta(qualname.rsplit(".", 1)[-1], (), {"_children": {}, "__qualname__": qualname})
    return cache[qualname]


class _PlaceholderModule(types.ModuleType):
    """A module whose missing attributes are placeholders (looked up, and recorded, on every access)."""

    def __init__(self, name):
        super().__init__(name)
        self.__path__ = []  # a package: submodules come from the finder below
        self._children = {}

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        TOUCHED.append((f"{self.__name__}.{name}", "attribute"))
        return _child(self._children, f"{self.__name__}.{name}")


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves every `habitat_sim.*` / `magnum.*` submodule as a placeholder module."""

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ROOTS and "." in name:
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        return None

    def create_module(self, spec):
        return _PlaceholderModule(spec.name)

    def exec_module(self, module):
        pass


def install(module_name: str) -> _PlaceholderModule:
    """Replaces sys.modules[module_name] (the package being imported) with a placeholder module."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.append(_Finder())
    module = _PlaceholderModule(module_name)
    sys.modules[module_name] = module
    return module
