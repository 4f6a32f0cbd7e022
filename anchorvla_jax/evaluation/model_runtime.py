"""A trained policy in the simulator: `inference.Policy` behind the rollout's interface

    policy.initial_memory(task_ids, rngs) -> memory        # per-env episode memory (a pytree)
    policy.act(observation, memory) -> (actions (B, k, 7) in the env's convention, memory)
    policy.observe(observation, memory) -> memory          # the steps between two `act` calls (k > 1)

`observation` = {"image": uint8 (B, H, W, 3), "state": (B, 7), "env_state": the env's state} (only the
scripted expert, `baselines.ExpertPolicy`, reads the privileged `env_state`). What is the simulator's own
lives here: task ids -> their instructions (`sim.tasks`), the one camera, and the env's action convention
[dx, dy, dz, axis-angle (3), gripper -1 closed / +1 open] (the policy answers in BridgeData's).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.evaluation.latency import LatencyMixin
from anchorvla_jax.inference.policy import Policy, PolicyOptions
from anchorvla_jax.sim import controller
from anchorvla_jax.sim import tasks as tasks_lib


def bridge_to_env_action(action):
    """(..., 7) data convention [dxyz, drpy, gripper 1 open / 0 closed] -> the env's [dxyz, axis-angle, -1/+1]:
    rpy (extrinsic xyz, transforms3d 'sxyz') -> rotation -> axis-angle, as SimplerEnv's `euler2axangle`;
    gripper 2 (open > 0.5) - 1."""
    flat = action.reshape(-1, action.shape[-1])
    rot = jax.vmap(controller.rpy_to_matrix)(flat[:, 3:6])
    axis_angle = jax.vmap(controller.matrix_to_axis_angle)(rot)
    gripper = 2.0 * (flat[:, 6:7] > 0.5).astype(flat.dtype) - 1.0
    return jnp.concatenate([flat[:, :3], axis_angle, gripper], axis=1).reshape(action.shape)


class PolicyRuntime(LatencyMixin):
    name = "model"

    def __init__(self, policy: Policy):
        if policy.config.num_cameras != 1:
            raise ValueError(f"the simulator renders one camera; this policy expects {policy.config.num_cameras}")
        if policy.action_dim != 7:
            raise ValueError(f"the simulator's WidowX takes 7-d actions; this policy predicts {policy.action_dim}")
        self.policy = policy
        self.camera = policy.cameras[0]
        self.execute_steps = policy.execute_steps
        self._env_actions = jax.jit(bridge_to_env_action)
        self._init_latency()

    @classmethod
    def from_checkpoint(cls, path, options: PolicyOptions = PolicyOptions(), step: int | None = None,
                        overrides: dict | None = None, tokenizer: str | None = None) -> "PolicyRuntime":
        return cls(Policy.from_checkpoint(path, options, step=step, overrides=overrides, tokenizer=tokenizer))

    @classmethod
    def from_pretrained(cls, directory, options: PolicyOptions = PolicyOptions()) -> "PolicyRuntime":
        """A portable policy directory (`python -m anchorvla_jax.inference.export`)."""
        return cls(Policy.from_pretrained(directory, options))

    @property
    def config(self):
        return self.policy.config

    @property
    def experiment_config(self):
        return self.policy.experiment_config

    def initial_memory(self, task_ids, rngs) -> dict:
        instructions = [tasks_lib.INSTRUCTIONS[int(t)] for t in np.asarray(task_ids)]
        return self.policy.start_episodes(instructions, rngs)

    def _policy_observation(self, observation: dict) -> dict:
        return {"images": {self.camera: observation["image"]}, "state": observation["state"]}

    def _act(self, observation: dict, memory: dict):
        out, memory = self.policy.act_batch(self._policy_observation(observation), memory)
        return self._env_actions(out["actions"]), memory, out["action_chunk"]

    def act(self, observation: dict, memory: dict):
        actions, memory, _ = self._timed(self._act, observation, memory)
        return actions, memory

    def act_with_chunk(self, observation: dict, memory: dict):
        """(env actions (B, k, 7), memory, the un-normalised data-convention chunk (B, horizon, 7))."""
        return self._timed(self._act, observation, memory)

    def observe(self, observation: dict, memory: dict) -> dict:
        return self.policy.observe_batch(self._policy_observation(observation), memory)

    def describe(self) -> dict:
        m = self.policy.metadata()
        return {
            "policy": "model", "checkpoint": m["source"], "variant": m["variant"], "anchor_format": m["anchor_format"],
            "image_size": m["image_size"]["height"], "num_inference_steps": m["num_inference_steps"],
            "execute_steps": m["execute_steps"], "temporal_ensemble": m["temporal_ensemble"],
            "anchor_refresh_threshold": m["anchor_refresh_threshold"],
            "anchor_embeddings_cached": m["anchor_embeddings_cached"],
            "anchor_prefix_cached": m["anchor_prefix_cached"],
            **{key: m[key] for key in ("tokenizer", "prompt_length", "prompt_truncated", "truncated_instructions")},
        }
