"""The measures StreamVLN's `config/vln_r2r.yaml` names beyond habitat-lab 0.2.4's own, as habitat measures.

StreamVLN's config asks for `OracleSuccess` and `OracleNavigationError`, which only StreamVLN's (and VLN-CE's)
`habitat_extensions` register. `register_measures()` registers our implementations of the two under those names
when no imported module has (docs/streamvln_facts.md, "Metrics"), so the worker runs StreamVLN's config on plain
habitat-lab. They read the DistanceToGoal measure, as the originals do, and agree with
`streamvln_jax.vlnce.metrics` (tests/test_worker_habitat.py). habitat is imported inside the function: this
module is imported only under habitat's Python, by the Habitat adapter.
"""

from __future__ import annotations

from streamvln_jax.vlnce.metrics import ORACLE_SUCCESS_DISTANCE

DISTANCE_TO_GOAL = "distance_to_goal"


def register_measures() -> None:
    from habitat.core.embodied_task import Measure
    from habitat.core.registry import registry

    class _FromDistanceToGoal(Measure):
        """Updated from the task's distance_to_goal, after it (habitat updates measures in config order)."""

        cls_uuid = ""

        def _get_uuid(self, *args, **kwargs) -> str:
            return self.cls_uuid

        def reset_metric(self, *args, episode, task, **kwargs) -> None:
            task.measurements.check_measure_dependencies(self.uuid, [DISTANCE_TO_GOAL])
            self._metric = self.initial
            self.update_metric(episode=episode, task=task)

        def update_metric(self, *args, episode, task, **kwargs) -> None:
            self._metric = self.combine(self._metric, task.measurements.measures[DISTANCE_TO_GOAL].get_metric())

    class OracleSuccess(_FromDistanceToGoal):
        """1 once the distance has been below 3.0 m at reset or after any step (StreamVLN hard-codes 3.0)."""

        cls_uuid = "oracle_success"
        initial = 0.0

        @staticmethod
        def combine(metric: float, distance: float) -> float:
            return float(metric or distance < ORACLE_SUCCESS_DISTANCE)

    class OracleNavigationError(_FromDistanceToGoal):
        """The smallest distance to the goal so far."""

        cls_uuid = "oracle_navigation_error"
        initial = float("inf")

        @staticmethod
        def combine(metric: float, distance: float) -> float:
            return min(metric, float(distance))

    for measure in (OracleSuccess, OracleNavigationError):
        if registry.get_measure(measure.__name__) is None:
            registry.register_measure(measure)
