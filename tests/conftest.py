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
