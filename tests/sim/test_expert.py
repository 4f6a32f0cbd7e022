"""The scripted expert on one canonical episode of each task (one batched, physics-only rollout).

The >= 90% figure over all 24 canonical episodes per task is `benchmarks/expert_canonical.py`
(about 15 s on the C engine on two CPU cores; docs/benchmarks.md)."""

import numpy as np
import pytest

from anchorvla_jax.sim import tasks


@pytest.mark.parametrize("task", range(4))
def test_expert_succeeds_on_canonical_episodes(canonical_expert_rollout, task):
    task_ids, final_state, _ = canonical_expert_rollout
    metrics = final_state.metrics
    mine = task_ids == task
    assert final_state.done[mine].all()  # success is read at the final step of each episode
    assert not metrics["invalid"][mine].any()
    assert metrics["success"][mine].all(), f"{tasks.TASK_NAMES[task]}: the expert failed its canonical episode"
    # The success at the final step agrees with the trace.
    steps = final_state.info["max_steps"][mine]
    trace = metrics["success_trace"][mine]
    np.testing.assert_array_equal(trace[np.arange(len(steps)), steps - 1], metrics["success"][mine])


@pytest.mark.parametrize("task", range(4))
def test_gripper_closes_and_holds_each_object_while_the_arm_moves(canonical_expert_rollout, task):
    """A grasp (both fingers, 5 consecutive steps) and a stretch where the object is lifted > 4 cm and
    stays within 3 cm of the TCP while the TCP travels > 5 cm."""
    task_ids, final_state, (records, _, _) = canonical_expert_rollout
    mine = np.where(task_ids == task)[0]
    held_and_moved = []
    for b in mine:
        source, tcp = records["source"][:, b], records["tcp"][:, b]
        rest_z = tasks.SOURCE_REST_Z[task]
        held = (source[:, 2] > rest_z + 0.04) & (np.linalg.norm(source - tcp, axis=1) < 0.03)
        travel = 0.0
        if held.any():
            steps = np.where(held)[0]
            travel = np.linalg.norm(tcp[steps.max(), :2] - tcp[steps.min(), :2])
        held_and_moved.append(travel > 0.05)
    assert all(held_and_moved)
    assert final_state.metrics["grasp"][mine].all()
