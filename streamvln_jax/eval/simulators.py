"""The simulators `eval --sim` (and collection) select by name: name -> a `protocols.Simulator`."""

from __future__ import annotations

from streamvln_jax.errors import UserError
from streamvln_jax.protocols import Simulator
from streamvln_jax.sim.gridworld import GridWorld

SIMULATORS: dict[str, Simulator] = {"gridworld": GridWorld()}


def register_simulator(name: str, simulator: Simulator) -> None:
    """Makes `simulator` selectable as `--sim name` (a name already taken is an error)."""
    if name in SIMULATORS and SIMULATORS[name] != simulator:
        raise ValueError(f"simulator {name!r} is already registered")
    SIMULATORS[name] = simulator


def get_simulator(name: str) -> Simulator:
    if name not in SIMULATORS:
        raise UserError(f"--sim {name}: not a registered simulator (registered: {', '.join(sorted(SIMULATORS))})")
    return SIMULATORS[name]
