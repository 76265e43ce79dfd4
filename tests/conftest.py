"""Test setup: 8 fake CPU devices (sharding tests), CPU platform, deterministic float32 matmuls."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
sys.path.insert(0, os.path.dirname(__file__))  # tests/torch_reference.py and other helpers

try:
    import jax  # noqa: E402
except ModuleNotFoundError:  # the client distribution's Python 3.9 venv (.ci/run) runs the JAX-free tests only
    jax = None
if jax is not None:
    jax.config.update("jax_default_matmul_precision", "highest")


if jax is not None:
    import gc

    import pytest

    @pytest.fixture(autouse=True, scope="module")
    def _release_compiled_programs():
        """Each test module's compiled programs are dropped after it, so one pytest process does not hold every
        executable of the suite. Without this, two full runs of the suite crashed inside XLA's CPU compiler
        (SIGSEGV, then SIGABRT) after about 75% of the tests; the cause was not pinned down."""
        yield
        jax.clear_caches()
        gc.collect()
