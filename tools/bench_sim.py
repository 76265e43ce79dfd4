"""GridWorld-CE throughput: env steps/s with RGB-D at 384x384 for batch 1, 8, 32 and without rendering.

    python tools/bench_sim.py [--steps 20] [--out bench_sim.json]
Prints a table (ratios against batch 1 with rendering, measured in the same run) and writes JSON."""

import argparse
import json
import time

import jax
import numpy as np

from streamvln_jax.sim import core
from streamvln_jax.sim.scene import generate_scene, stack_scenes


def measure(params, batch, steps, scene_np):
    scene = core.to_device(stack_scenes([scene_np] * batch))
    nav = np.argwhere(np.asarray(scene_np.obstacle_distance) > 0.3)
    xz = (nav[:batch * 37 : 37][:batch] + 0.5) * float(scene_np.res) + np.asarray(scene_np.origin)
    field = np.zeros((batch,) + scene_np.height.shape, np.float32)
    episode = core.EpisodeArrays(
        start_position=np.stack([xz[:, 0], np.full(batch, float(scene_np.floor_y)), xz[:, 1]], 1).astype(np.float32),
        start_yaw=np.linspace(0, 6, batch).astype(np.float32), goal=np.zeros((batch, 3), np.float32),
        reference_path=np.zeros((batch, core.MAX_REF_POINTS, 3), np.float32),
        reference_mask=np.zeros((batch, core.MAX_REF_POINTS), bool), gt_locations=np.zeros((batch, core.MAX_GT, 3), np.float32),
        gt_mask=np.zeros((batch, core.MAX_GT), bool), distance_field=field, waypoint_fields=np.zeros((batch, 0) + scene_np.height.shape, np.float32),
    )
    episode = core.to_device(episode)
    state = jax.vmap(lambda s, e: core.reset(params, s, e)[0])(scene, episode)
    step = jax.jit(jax.vmap(lambda s, e, st, a: core.step(params, s, e, st, a)))
    actions = np.array([1, 2, 1, 3, 1, 1], np.int32)
    out = step(scene, episode, state, np.full(batch, 1, np.int32))
    jax.block_until_ready(out)
    start = time.perf_counter()
    for t in range(steps):
        state, obs, _ = step(scene, episode, state, np.full(batch, actions[t % 6], np.int32))
    jax.block_until_ready(obs)
    return batch * steps / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--out", default="bench_sim.json")
    args = parser.parse_args()
    scene = generate_scene(0)
    cases = [("384x384 RGB-D", core.EnvParams(), b) for b in (1, 8, 32)]
    cases += [("112x112 RGB-D", core.EnvParams(height=112, width=112), 8), ("no render", core.EnvParams(render=False), 32)]
    rows = []
    for name, params, batch in cases:
        rows.append({"case": name, "batch": batch, "steps_per_s": measure(params, batch, args.steps, scene)})
    base = rows[0]["steps_per_s"]
    print(f"device: {jax.devices()[0].device_kind}")
    print(f"{'case':<16}{'batch':>6}{'steps/s':>12}{'ratio':>8}")
    for r in rows:
        r["ratio_vs_b1_384"] = r["steps_per_s"] / base
        print(f"{r['case']:<16}{r['batch']:>6}{r['steps_per_s']:>12.1f}{r['ratio_vs_b1_384']:>8.2f}")
    with open(args.out, "w") as f:
        json.dump({"device": jax.devices()[0].device_kind, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
