"""Fake `habitat.core.embodied_task.Measure`: a base class for the worker's measures (the fake Env computes its
three measures itself and never instantiates registered ones)."""


class Measure:
    def __init__(self, *args, **kwargs):
        self.uuid = self._get_uuid()
        self._metric = None

    def get_metric(self):
        return self._metric
