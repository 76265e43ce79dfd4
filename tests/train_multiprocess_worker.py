"""One of two JAX processes on localhost (run by test_train_multiprocess.py): 2 CPU devices each, a (1, 2, 2) mesh
over both processes, a few sharded train steps on per-process batches; writes its losses as JSON."""

import json
import os
import sys

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"

import jax  # noqa: E402

jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU collectives across processes

from streamvln_jax.train import sharding  # noqa: E402


def main(process_id: int, port: int, out_path: str, steps: int) -> None:
    sharding.initialize_distributed(f"localhost:{port}", 2, process_id)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from streamvln_jax.train import optimizer as opt_lib
    from streamvln_jax.train import step as step_lib
    from streamvln_jax.train.synthetic import SyntheticWindows
    from train_helpers import tiny_config

    config = tiny_config("train.batch_size=4", "mesh.data=1", "mesh.fsdp=2", "mesh.tensor=2", "train.warmup_ratio=0")
    mesh = sharding.make_mesh(config.mesh)
    optimizer = opt_lib.make_optimizer(config.train, steps, config.model)
    state = step_lib.init_state(config, mesh, optimizer)
    train_step = step_lib.make_train_step(config, mesh, optimizer, steps)
    batches = SyntheticWindows(config, 4, num_windows=8, shard_index=jax.process_index(), shard_count=2)
    losses = []
    for _ in range(steps):
        state, metrics = train_step(state, sharding.global_batch(mesh, step_lib.select_batch(next(batches))))
        losses.append(float(jax.device_get(metrics["loss"])))
    with open(out_path, "w") as f:
        json.dump({"process": jax.process_index(), "processes": jax.process_count(),
                   "devices": jax.device_count(), "losses": losses}, f)
    jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], int(sys.argv[4]))
