"""Batched closed-loop episodes: every requested task x episode x seed in one batch of environments (or in
chunks of one fixed batch size, so that the env and the policy compile once), the policy acting in the loop.

Episode ids 0..23 are SimplerEnv's canonical layouts; ids past 23 use random layouts drawn from the seed (asked
for explicitly: `random_layouts`).
A seed also seeds each env's policy rng: env (task, episode, seed) gets fold_in(fold_in(fold_in(key(seed),
task), episode), 0), whatever batch it runs in.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.sim import tasks as tasks_lib


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    task: int
    episode_id: int
    seed: int


def episode_specs(task_ids: Sequence[int], episodes: int, seeds: Sequence[int], random_layouts: bool = False
                  ) -> list[EpisodeSpec]:
    """Every (task, episode, seed); episodes past the canonical 24 (random layouts) only with `random_layouts`."""
    if episodes > tasks_lib.NUM_CANONICAL_EPISODES and not random_layouts:
        raise ValueError(f"{episodes} episodes per task: SimplerEnv has {tasks_lib.NUM_CANONICAL_EPISODES} canonical "
                         "layouts; pass random_layouts=True (eval.py --random-layouts) for random ones past them")
    out = []
    for seed in seeds:
        for task in task_ids:
            for e in range(episodes):
                out.append(EpisodeSpec(int(task), e if e < tasks_lib.NUM_CANONICAL_EPISODES else -1, int(seed)))
    return out


def env_rng(spec: EpisodeSpec, index_in_task: int) -> jax.Array:
    key = jax.random.PRNGKey(spec.seed)
    return jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, spec.task), index_in_task), 0)


def make_env(image_size: int, max_steps: int | None, render: bool = True, backend: str = "auto",
             occlusion: str = "none") -> env_lib.BridgeEnv:
    """backend: "auto" (the C engine on CPU hosts, MJX elsewhere), "mujoco" or "mjx" (`sim.env`). occlusion:
    "none" or "target" (`sim.OCCLUSIONS`: the occlusion stress, `BridgeEnvConfig.occlusion`)."""
    return env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=render, image_width=image_size, image_height=image_size,
                                                     max_episode_steps=max_steps, backend=backend,
                                                     occlusion=occlusion))


def run_batch(env, policy, specs: Sequence[EpisodeSpec], rng_keys, reset_rng, record_frames: bool = False,
              progress: bool = True, desc: str = "eval"):
    """One batch of episodes to the end. Returns (final env state (host), frames (T, B, H, W, 3) or None,
    the policy's final memory)."""
    task_ids = np.asarray([s.task for s in specs], np.int32)
    episode_ids = np.asarray([s.episode_id for s in specs], np.int32)
    state = env.reset(reset_rng, episode_ids, task_ids)
    memory = policy.initial_memory(task_ids, rng_keys)
    num_steps = int(env.trace_length)
    frames = []
    k = policy.execute_steps
    bar = tqdm(total=num_steps, desc=desc, disable=not progress, dynamic_ncols=True, leave=False)
    actions = None
    try:
        for step in range(num_steps):
            observation = {"image": state.obs.get("image"), "state": state.obs["state"], "env_state": state}
            if record_frames and "image" in state.obs:
                frames.append(np.asarray(jax.device_get(state.obs["image"])))
            if step % k == 0:
                actions, memory = policy.act(observation, memory)
            else:
                memory = policy.observe(observation, memory)
            state = env.step(state, actions[:, step % k])
            bar.update(1)
            if step % 10 == 9 and bool(jax.device_get(jnp.all(state.done))):
                bar.update(num_steps - step - 1)
                break
    finally:
        bar.close()
    if record_frames and "image" in state.obs:
        frames.append(np.asarray(jax.device_get(state.obs["image"])))
    return jax.device_get(state), (np.stack(frames) if frames else None), memory


def evaluate(env, policy, task_ids: Sequence[int], episodes: int, seeds: Sequence[int], batch_size: int | None = None,
             record_frames: bool = False, progress: bool = True, random_layouts: bool = False) -> dict:
    """Runs every episode; returns {"episodes": per-episode dicts, "frames": per-episode (T, H, W, 3) or None,
    "wall_s": seconds}."""
    specs = episode_specs(task_ids, episodes, seeds, random_layouts)
    index_in_task = [i % episodes for i in range(len(specs))]
    batch_size = len(specs) if not batch_size else min(batch_size, len(specs))
    results, all_frames = [], []
    start = time.perf_counter()
    for chunk_start in range(0, len(specs), batch_size):
        chunk = specs[chunk_start:chunk_start + batch_size]
        indices = index_in_task[chunk_start:chunk_start + batch_size]
        real = len(chunk)
        # Pad the last chunk to the batch size (same shapes: no recompilation); padded envs are dropped.
        chunk = chunk + [chunk[-1]] * (batch_size - real)
        indices = indices + [indices[-1]] * (batch_size - real)
        keys = jnp.stack([env_rng(s, i) for s, i in zip(chunk, indices)])
        seed = chunk[0].seed
        reset_rng = jax.random.fold_in(jax.random.PRNGKey(seed), 1_000_003 + chunk_start)
        final, frames, memory = run_batch(env, policy, chunk, keys, reset_rng, record_frames, progress,
                                          desc=f"eval {chunk_start // batch_size + 1}/{-(-len(specs) // batch_size)}")
        m, info = final.metrics, final.info
        refreshes = None
        if isinstance(memory, dict) and "anchor_refreshes" in memory:
            refreshes = np.asarray(jax.device_get(memory["anchor_refreshes"]))
        for b in range(real):
            spec = chunk[b]
            limit = int(info["max_steps"][b])
            results.append({
                "task": tasks_lib.TASK_NAMES[spec.task],
                "task_id": spec.task,
                "instruction": tasks_lib.INSTRUCTIONS[spec.task],
                "episode_id": int(spec.episode_id if spec.episode_id >= 0 else indices[b]),
                "random_layout": spec.episode_id < 0,
                "seed": spec.seed,
                "success": bool(m["success"][b]),
                "ever_success": bool(m["ever_success"][b]),
                "success_trace": [bool(v) for v in np.asarray(m["success_trace"][b])[:limit]],
                "grasp": bool(m["grasp"][b]),
                "retries": int(m["retries"][b]),
                "invalid": bool(m["invalid"][b]),
                "steps": int(info["step"][b]),
                "anchor_refreshes": None if refreshes is None else int(refreshes[b]),
            })
            all_frames.append(None if frames is None else frames[: int(info["step"][b]) + 1, b])
    return {"episodes": results, "frames": all_frames, "wall_s": time.perf_counter() - start}
