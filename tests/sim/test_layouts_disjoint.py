"""Demonstration layouts never coincide with the 24 canonical evaluation layouts of a task (issue 19): the rule
(`tasks.coincides_with_canonical`: source and target within 2 cm, source yaw within 20 degrees modulo the box's
symmetry), `random_layout` never drawing one, and `collect.collect_episodes` dropping and counting any that slips
through."""

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.sim import collect, tasks


def test_rule_on_shifted_and_turned_canonical_layouts():
    c = tasks.canonical_layouts()
    for task in range(tasks.NUM_TASKS):
        src, yaw, tgt = c["source_xy"][task], c["source_yaw"][task], c["target_xy"][task]
        t = np.full(24, task)
        assert tasks.coincides_with_canonical(t, src, yaw, tgt).all()
        # box: half turn
        assert tasks.coincides_with_canonical(t, src + [0.012, 0.0], yaw + np.pi, tgt - [0.0, 0.012]).all()
        # 2.5 cm off the grids (cube corners 5 cm apart; the eggplant's grid is 2 cm x 1 cm, its basket never moves)
        if task != tasks.EGGPLANT:
            assert not tasks.coincides_with_canonical(t, src + [0.025, 0.0], yaw, tgt + [0.025, 0.0]).any()
            assert not tasks.coincides_with_canonical(t, src, yaw, tgt + [0.0, 0.025]).any()
        else:
            assert not tasks.coincides_with_canonical(t, src + [0.045, 0.0], yaw, tgt).any()
        # 30 degrees from every canonical yaw of the task (cube: modulo a quarter turn)
        far = np.deg2rad(30.0) if task != tasks.EGGPLANT else np.deg2rad(22.5)  # eggplant yaws are 45 degrees apart
        assert not tasks.coincides_with_canonical(t, src, yaw + far, tgt).any()


def test_random_layouts_never_coincide():
    n = 2048
    draw = jax.jit(jax.vmap(tasks.random_layout))
    for task in range(tasks.NUM_TASKS):
        src, yaw, tgt, _ = map(np.asarray, draw(jax.random.split(jax.random.PRNGKey(task), n), jnp.full(n, task)))
        assert not tasks.coincides_with_canonical(np.full(n, task), src, yaw, tgt).any()
        assert np.all(np.linalg.norm(src - tgt, axis=-1) >= tasks.MIN_SEPARATION[task] - 1e-6)  # float32 draws


def test_collect_drops_and_counts_coincident_layouts_and_failures(monkeypatch):
    c = tasks.canonical_layouts()
    task_ids = np.array([tasks.SPOON, tasks.SPOON, tasks.CUBE])
    layouts = np.array([
        [0.30, 0.0, 0.3, 0.30, 0.12, -np.pi],  # random, succeeds: kept
        [*c["source_xy"][0, 5], c["source_yaw"][0, 5], *c["target_xy"][0, 5], -np.pi],  # canonical: dropped
        [0.25, 0.05, 0.0, 0.35, -0.05, -np.pi],  # random, fails: dropped
    ], np.float32)
    steps, b = 6, len(task_ids)

    class State:
        metrics = {"success": np.array([True, True, False])}
        info = {"layout": layouts}

    records = {"state": np.zeros((steps, b, 7), np.float32), "image": np.zeros((steps, b, 8, 8, 3), np.uint8),
               "phase": np.zeros((steps, b), np.int32)}
    actions = np.zeros((steps, b, 7), np.float32)
    monkeypatch.setattr(collect.expert, "rollout",
                        lambda *a, **k: (State(), (records, actions, np.zeros((steps, b), bool))))
    report = collect.new_report()
    kept = collect.collect_episodes(None, task_ids, jax.random.PRNGKey(0), 0.5, keep_failures=False, report=report)
    assert [e["task"] for e in kept] == [tasks.SPOON]
    np.testing.assert_allclose(kept[0]["layout"], layouts[0])
    assert report["widowx_spoon_on_towel"] == {"attempted": 2, "failed": 0, "coincident": 1}
    assert report["widowx_stack_cube"] == {"attempted": 1, "failed": 1, "coincident": 0}
    # kept failures are still never on a canonical layout
    kept = collect.collect_episodes(None, task_ids, jax.random.PRNGKey(0), 0.5, keep_failures=True)
    assert [e["task"] for e in kept] == [tasks.SPOON, tasks.CUBE]
