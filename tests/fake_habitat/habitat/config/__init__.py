"""Fake `habitat.config`: omegaconf-like nodes (read-only unless inside `read_write`, no new keys) and
`read_write`, as habitat-lab 0.2.4 exposes them."""

import contextlib


class ReadonlyConfigError(AttributeError):
    """omegaconf raises this when a read-only config is written."""


class ConfigKeyError(KeyError):
    """omegaconf raises this for a key a structured config does not have."""


class Node:
    """Attribute and item access over a fixed set of keys; dicts assigned to it become nodes."""

    def __init__(self, values: dict, open_keys: bool = False):
        object.__setattr__(self, "_values", {k: _wrap(v) for k, v in values.items()})
        object.__setattr__(self, "_readonly", True)
        object.__setattr__(self, "_open_keys", open_keys)  # a Dict[str, X] node (measurements) takes new keys

    def __getattr__(self, name):
        values = object.__getattribute__(self, "_values")
        if name not in values:
            raise ConfigKeyError(f"Key '{name}' is not in struct")
        return values[name]

    def __getitem__(self, name):
        return self.__getattr__(name)

    def __setattr__(self, name, value):
        if self._readonly:
            raise ReadonlyConfigError(f"Cannot change read-only config container (key {name!r})")
        if name not in self._values and not self._open_keys:
            raise ConfigKeyError(f"Key '{name}' is not in struct")
        wrapped = _wrap(value, open_keys=isinstance(value, dict) and not value)
        if isinstance(wrapped, Node):
            wrapped._set_readonly(False)
        self._values[name] = wrapped

    __setitem__ = __setattr__

    def __contains__(self, name):
        return name in self._values

    def __iter__(self):
        return iter(self._values)

    def keys(self):
        return self._values.keys()

    def items(self):
        return self._values.items()

    def _set_readonly(self, flag: bool) -> None:
        object.__setattr__(self, "_readonly", flag)
        for value in self._values.values():
            if isinstance(value, Node):
                value._set_readonly(flag)


def _wrap(value, open_keys: bool = False):
    if isinstance(value, Node):
        return value
    if isinstance(value, dict):
        return Node(value, open_keys=open_keys)
    return value


@contextlib.contextmanager
def read_write(config: Node):
    """habitat.config.read_write: the config is writable inside the block only."""
    config._set_readonly(False)
    try:
        yield config
    finally:
        config._set_readonly(True)
