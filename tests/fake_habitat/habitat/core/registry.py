"""Fake `habitat.core.registry.registry`: the names the fake Env knows, and register_measure."""


class _Registry:
    def __init__(self):
        self.measures = {"DistanceToGoal": object, "Success": object, "SPL": object}

    def get_dataset(self, name):
        from habitat import DATASETS

        return DATASETS.get(name)

    def get_simulator(self, name):
        return object if name == "Sim-v0" else None

    def get_measure(self, name):
        return self.measures.get(name)

    def register_measure(self, measure):
        self.measures[measure.__name__] = measure
        return measure


registry = _Registry()
