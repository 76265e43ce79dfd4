"""Test setup: 8 fake CPU devices (sharding tests), CPU platform, unoptimised LLVM code, deterministic float32
matmuls."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    flags += " --xla_force_host_platform_device_count=8"
# LLVM without optimisation: the suite compiles its programs far more than it runs them. XLA's HLO passes are the
# same and so are the numbers (the quickstart's pinned losses are bit-identical). CPU seconds on the 2-core machine:
# tests/test_agent_lanes.py 90 s instead of 130 s (twice each), two SLURM-launched trainings 89 s instead of 111 s;
# compute-bound files pay a little (test_learning.py with test_train_step.py: 127 s instead of 120 s). The suite
# (.ci/run on a fresh clone, quiet machine) took 467 and 871 s at 248821a and 6935b85, against 813, 847 and 1021 s
# at 952eea9 and 71a7037 without it.
# The processes the tests start inherit it (multihost_helpers.xla_flags).
if "xla_backend_optimization_level" not in flags:
    flags += " --xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = flags.strip()
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
sys.path.insert(0, os.path.dirname(__file__))  # tests/torch_reference.py and other helpers

try:
    import jax  # noqa: E402
except ModuleNotFoundError:  # the client distribution's Python 3.9 venv (.ci/run) runs the JAX-free tests only
    jax = None
if jax is not None:
    jax.config.update("jax_default_matmul_precision", "highest")

# One persistent compilation cache per test session, shared by the pytest-xdist workers and every subprocess that
# inherits the environment (the CLIs, the launch scripts' and multi-process training's processes): a program that
# several test modules or processes compile (the same HLO, jaxlib, XLA flags, devices and compile options: JAX's
# cache key) is compiled once and loaded after. The folder is new per session and removed at its end, so nothing
# is carried between sessions. A hit still counts in the no-recompile tests: JAX times the cache lookup as
# "/jax/core/compile/backend_compile_duration" (jax/_src/interpreters/pxla.py, _cached_compilation).
_OWN_CACHE = []  # the folder this process made (the controller, or a run without workers)


def pytest_configure(config):
    if jax is None or os.environ.get("STREAMVLN_TEST_JAX_CACHE") == "off":  # "off": every program compiles
        return
    if "STREAMVLN_TEST_JAX_CACHE" not in os.environ:  # pytest-xdist's workers inherit the controller's folder
        import tempfile

        folder = tempfile.mkdtemp(prefix="streamvln_jax_cache_")
        _OWN_CACHE.append(folder)
        os.environ.update(STREAMVLN_TEST_JAX_CACHE=folder, JAX_COMPILATION_CACHE_DIR=folder,
                          JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                          JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1")
    jax.config.update("jax_compilation_cache_dir", os.environ["STREAMVLN_TEST_JAX_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def pytest_unconfigure(config):
    import shutil

    for folder in _OWN_CACHE:
        shutil.rmtree(folder, ignore_errors=True)


# pytest-xdist's unit of work (README: `--dist loadgroup`) is a test file, so a file's module fixtures are built
# once, except that the files of one entry here share a worker, the later after the earlier:
# - lanes/prefix and refill/rollout_pruning compile the same programs (one compilation-cache key: config, batch,
#   shapes); in one worker the later file loads them instead of compiling them at the same time in the other worker.
#   Found by logging the cache keys of a whole run: these were the only keys compiled twice (51 s of compiles).
# - launch_scripts/train_multiprocess both train on the session's GridWorld-CE data (multihost_helpers): in two
#   workers, one waited about 20 s, idle, while the other built it.
SAME_WORKER = [("test_agent_lanes.py", "test_agent_prefix.py"), ("test_eval_refill.py", "test_eval_rollout_pruning.py"),
               ("test_launch_scripts.py", "test_train_multiprocess.py")]


def pytest_collection_modifyitems(config, items):
    import pytest

    if not config.pluginmanager.hasplugin("xdist"):  # the Python 3.9 client venv (.ci/run) has no pytest-xdist
        return
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group(next((files[0] for files in SAME_WORKER if name in files), name)))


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
