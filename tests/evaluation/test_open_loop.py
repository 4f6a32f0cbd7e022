"""The open-loop check's arithmetic (evaluation/open_loop.py): chunk targets stop at the episode's end, a policy that
predicts the expert's chunks scores zero error and full gripper agreement, one that flips the gripper scores none."""

import numpy as np

from anchorvla_jax.data.standardize import StandardizeConfig
from anchorvla_jax.evaluation import open_loop


def _episode(n, rng):
    action = rng.normal(scale=0.01, size=(n, 7)).astype(np.float32)
    action[:, 6] = (np.arange(n) < n // 2).astype(np.float32)  # open, then closed: one switch
    return {"task": 0, "state": rng.normal(size=(n, 7)).astype(np.float32), "action": action, "layout": np.zeros(6)}


def test_chunk_targets_stop_at_the_end():
    actions = np.arange(4, dtype=np.float32)[:, None].repeat(7, 1)
    targets, ok = open_loop.chunk_targets(actions, np.ones(4, bool), 3)
    assert targets[2, :, 0].tolist() == [2, 3, 3] and ok[2].tolist() == [True, True, False]
    assert ok[3].tolist() == [True, False, False]


def test_perfect_and_flipped_predictions():
    rng = np.random.default_rng(0)
    episodes = [_episode(9, rng), _episode(6, rng)]
    horizon, commanded = 3, StandardizeConfig(relabel_actions_from_state=False, drop_first_step=False,
                                              drop_last_step=False)
    chunks = np.zeros((2, 9, horizon, 7), np.float32)
    for b, e in enumerate(episodes):
        chunks[b, :len(e["action"])] = open_loop.chunk_targets(e["action"], np.ones(len(e["action"]), bool), horizon)[0]
    stats = {"q01": [-0.02] * 6 + [0.0], "q99": [0.02] * 6 + [1.0], "mean": [0.0] * 7}
    report = open_loop.compare(chunks, episodes, stats, commanded)
    assert np.allclose(report["chunk_vs_cmd"]["mae"], 0) and np.allclose(report["chunk_vs_label"]["mae"], 0)
    assert report["gripper_agreement_chunk"] == 1.0 and report["gripper_switches_policy"] == [1, 1]
    assert report["mean_vs_label"]["mae"][6] > 0.3  # the constant predictor misses the binary gripper
    chunks[..., 6] = 1 - chunks[..., 6]
    flipped = open_loop.compare(chunks, episodes, stats, commanded)
    assert flipped["gripper_agreement_chunk"] == 0.0 and np.isclose(flipped["chunk_vs_cmd"]["normalised_mae"][6], 2.0)
