"""Environment throughput: env steps per second (one step = one 5 Hz action with all its physics
sub-steps), physics only and with rendering, for several batch sizes, printed as a table.

    python -m anchorvla_jax.sim.bench                       # CPU-sized defaults
    python -m anchorvla_jax.sim.bench --batch-sizes 256,1024 --image-size 224 --steps 20
    python -m anchorvla_jax.sim.bench --batch-sizes 1024 --modes physics,render,render_model

Modes: `physics` (no image), `render` (the env's default: SimplerEnv's visual matching, `sim.visual`:
robot and task objects composited over the real photo), `render_model` (every visible geom of the model
with the model's square-pixel cameras and no photo: the renderer before visual matching, for comparison).

Each figure is the median over `--repeats` timed calls of `--steps` env steps (compile excluded; a jitted scan on
MJX, a host loop on the C engine), with random small actions, on a batch that mixes the four tasks.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax import sim
from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.sim import render, scene, tasks

MODES = ("physics", "render", "render_model")


def model_render_fn(mj_model, width: int, height: int):
    """All visible geoms of the model (table plane included), the model's cameras, no photo."""
    render_scene = render.scene_from_model(mj_model)
    cameras = [render.camera_from_model(mj_model, name, width, height)
               for name in ("third_person", "third_person_sink")]

    def render_fn(geom_xpos, geom_xmat, task):
        camera = jax.tree.map(lambda flat, sink: jnp.where(task == tasks.EGGPLANT, sink, flat), *cameras)
        return render.render(render_scene, camera, geom_xpos, geom_xmat).rgb

    return render_fn


def measure(env, batch_size: int, steps: int, repeats: int):
    task_ids = np.arange(batch_size) % 4
    episode_ids = np.arange(batch_size) % 24

    def small_actions(key):
        action = jax.random.uniform(key, (batch_size, 7), minval=-0.01, maxval=0.01)
        return action.at[:, 6].set(1.0)

    if env.jittable:
        @jax.jit
        def run(state, rng):
            state, _ = jax.lax.scan(lambda s, key: (env.step(s, small_actions(key)), None), state,
                                    jax.random.split(rng, steps))
            return state
    else:  # the C engine: a host loop (its step is not traceable)
        def run(state, rng):
            for action in jax.jit(jax.vmap(small_actions))(jax.random.split(rng, steps)):
                state = env.step(state, action)
            return state

    state = env.reset(jax.random.PRNGKey(0), episode_ids, task_ids)
    t0 = time.perf_counter()
    jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        state = env.reset(jax.random.PRNGKey(r), episode_ids, task_ids)
        jax.block_until_ready(state)
        t0 = time.perf_counter()
        jax.block_until_ready(run(state, jax.random.PRNGKey(100 + r)))
        times.append(time.perf_counter() - t0)
    elapsed = float(np.median(times))
    return batch_size * steps / elapsed, compile_s


def main(argv=None):
    on_cpu = jax.default_backend() == "cpu"
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-sizes", default="1,8" if on_cpu else "64,256,1024")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--steps", type=int, default=5 if on_cpu else 20)
    parser.add_argument("--repeats", type=int, default=2 if on_cpu else 3)
    parser.add_argument("--modes", default="physics,render")
    parser.add_argument("--batch-mode", default="auto", help="MJX: auto | vmap | map (see env.py)")
    parser.add_argument("--backend", default="auto", choices=("auto",) + sim.BACKENDS,
                        help="physics: MuJoCo's C engine or MJX (auto: the C engine on a CPU host)")
    args = parser.parse_args(argv)
    batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
    modes = args.modes.split(",")
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        parser.error(f"--modes: unknown {unknown}; choose from {MODES}")
    device = jax.devices()[0]
    rows = []
    for mode in modes:
        config = env_lib.BridgeEnvConfig(render=(mode != "physics"), image_width=args.image_size,
                                         image_height=args.image_size, batch_mode=args.batch_mode,
                                         backend=args.backend)
        render_fn = None
        if mode == "render_model":
            mj_model = scene.build_model(config.physics_timestep, config.solver_iterations, config.ls_iterations)
            render_fn = model_render_fn(mj_model, args.image_size, args.image_size)
        env = env_lib.BridgeEnv(config, render_fn=render_fn)
        for batch_size in batch_sizes:
            rate, compile_s = measure(env, batch_size, args.steps, args.repeats)
            batching = env.batch_mode if env.backend == "mjx" else f"C engine, {env.threads} threads"
            rows.append((mode, batch_size, rate, compile_s, batching, env.n_substeps))
            print(f"  {mode:8s} batch {batch_size:5d}: {rate:10.1f} env-steps/s (compile {compile_s:.0f} s)",
                  flush=True)
    print(f"\ndevice: {device.device_kind} ({jax.default_backend()}), physics dt {env.sim_dt} s, "
          f"{env.n_substeps} sub-steps per step, image {args.image_size}x{args.image_size}")
    print("| mode | batch | batching | env-steps/s | physics steps/s | compile (s) |")
    print("|---|---|---|---|---|---|")
    for mode, batch_size, rate, compile_s, batch_mode, substeps in rows:
        print(f"| {mode} | {batch_size} | {batch_mode} | {rate:.1f} | {rate * substeps:.0f} | {compile_s:.0f} |")


if __name__ == "__main__":
    main()
