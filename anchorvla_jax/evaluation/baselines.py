"""Sanity anchors behind the simulator policy interface (`model_runtime`): the scripted expert and a random policy."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from anchorvla_jax.evaluation.latency import LatencyMixin
from anchorvla_jax.placement import committed_inputs
from anchorvla_jax.sim import expert as expert_lib


class ExpertPolicy(LatencyMixin):
    """The simulator's scripted expert (privileged state) behind the same interface."""

    name = "expert"
    execute_steps = 1

    def __init__(self, env, noise_scale: float = 0.0):
        self.env = env
        self.noise_scale = noise_scale
        # Arguments committed (`placement`): the initial memory and the one a call returns share one compile.
        self._act = committed_inputs(jax.jit(lambda env_state, memory: self._core(env_state, memory)))
        self._init_latency()

    def _core(self, env_state, memory):
        actions, memory = expert_lib.expert_action(self.env, env_state, memory, self.noise_scale)
        return actions[:, None], memory

    def initial_memory(self, task_ids, rngs, expert_rng=None) -> expert_lib.ExpertState:
        rng = jax.random.PRNGKey(0) if expert_rng is None else expert_rng
        return expert_lib.init_expert(rng, len(task_ids), self.noise_scale)

    def act(self, observation, memory):
        return self._timed(self._act, observation["env_state"], memory)

    def observe(self, observation, memory):
        return memory

    def describe(self) -> dict:
        return {"policy": "expert", "noise_scale": self.noise_scale}


class RandomPolicy(LatencyMixin):
    """Uniform random deltas of BridgeData's typical size (|dxyz| <= 2 cm, |drot| <= 0.1 rad) and a random
    gripper: the floor any trained policy must beat."""

    name = "random"
    execute_steps = 1

    def __init__(self, max_translation: float = 0.02, max_rotation: float = 0.1):
        self.max_translation, self.max_rotation = max_translation, max_rotation
        self._act = committed_inputs(jax.jit(self._core))
        self._init_latency()

    def _core(self, memory):
        keys = jax.vmap(jax.random.split)(memory["rng"])
        scale = jnp.asarray([self.max_translation] * 3 + [self.max_rotation] * 3 + [1.0])

        def one(key):
            u = jax.random.uniform(key, (7,), minval=-1.0, maxval=1.0) * scale
            return u.at[6].set(jnp.where(u[6] > 0, 1.0, -1.0))

        return jax.vmap(one)(keys[:, 1])[:, None], {"rng": keys[:, 0]}

    def initial_memory(self, task_ids, rngs):
        return {"rng": jnp.asarray(rngs)}

    def act(self, observation, memory):
        return self._timed(self._act, memory)

    def observe(self, observation, memory):
        return memory

    def describe(self) -> dict:
        return {"policy": "random", "max_translation": self.max_translation, "max_rotation": self.max_rotation}
