"""The simulator's policy runtime (and, through it, `inference.Policy`): checkpoint layouts, batch-size
invariance, anchor caching and refresh, k-step execution and ensembling, the action conventions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anchorvla_jax.data import stats as stats_lib
from anchorvla_jax.evaluation import model_runtime as rt
from anchorvla_jax.inference.policy import PolicyOptions
from anchorvla_jax.sim import collect
from anchorvla_jax.training import checkpoint as ckpt_lib


@pytest.fixture(scope="module")
def runtime(tiny_checkpoint):
    return rt.PolicyRuntime.from_checkpoint(tiny_checkpoint)


def _observation(batch, seed, size=56):
    rng = np.random.default_rng(seed)
    return {"image": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
            "state": rng.normal(0, 0.05, (batch, 7)).astype(np.float32)}


def _keys(batch, seed):
    return jax.random.split(jax.random.PRNGKey(seed), batch)


def test_unknown_checkpoint_layout_is_a_clear_error(tmp_path):
    (tmp_path / "something").mkdir()
    with pytest.raises(ckpt_lib.CheckpointLayoutError, match="expected a training workdir"):
        rt.PolicyRuntime.from_checkpoint(tmp_path)
    with pytest.raises(ckpt_lib.CheckpointLayoutError, match="does not exist"):
        rt.PolicyRuntime.from_checkpoint(tmp_path / "missing")


def test_checkpoint_layouts_resolve_to_the_same_step(tiny_checkpoint):
    a = ckpt_lib.resolve_checkpoint(tiny_checkpoint)
    b = ckpt_lib.resolve_checkpoint(tiny_checkpoint / "checkpoints")
    c = ckpt_lib.resolve_checkpoint(tiny_checkpoint / "checkpoints" / "2")
    assert a == b == c and a[1] == 2
    with pytest.raises(ValueError, match="no checkpoint of step 7"):
        ckpt_lib.resolve_checkpoint(tiny_checkpoint, step=7)


def test_same_actions_for_one_env_or_96(runtime):
    """Env 0 sees the same observations, rng and memory alone and among 95 others: same chunks over two
    calls (the first stores the anchor and its embeddings, the second reuses them)."""
    task_one, task_many = np.array([1]), np.arange(96) % 4
    task_many[0] = 1
    keys_many = _keys(96, 3)
    mem1 = runtime.initial_memory(task_one, keys_many[:1])
    mem96 = runtime.initial_memory(task_many, keys_many)
    first_images = None
    compiled = runtime.policy._act.__wrapped__._cache_size()
    for call in range(2):
        obs96 = _observation(96, seed=10 + call)
        obs1 = {k: v[:1] for k, v in obs96.items()}
        first_images = obs96["image"] if first_images is None else first_images
        act1, mem1, chunk1 = runtime.act_with_chunk(obs1, mem1)
        act96, mem96, chunk96 = runtime.act_with_chunk(obs96, mem96)
        np.testing.assert_allclose(np.asarray(chunk1[0]), np.asarray(chunk96[0]), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(act1[0]), np.asarray(act96[0]), rtol=1e-4, atol=1e-5)
        # Other envs (other rngs and images) get other chunks: the comparison above is not vacuous.
        assert np.abs(np.asarray(chunk96[1]) - np.asarray(chunk96[0])).max() > 1e-4
    assert act1.shape == (1, 1, 7)
    assert set(np.unique(np.asarray(act96[..., 6]))) <= {-1.0, 1.0}
    # Without refresh the anchor stays the first frame.
    np.testing.assert_array_equal(np.asarray(mem96["anchor"][:, 0]), first_images)
    np.testing.assert_array_equal(np.asarray(mem1["anchor"][0]), np.asarray(mem96["anchor"][0]))
    # One compile per batch size: the second call's memory (a call's output) meets the first call's executable.
    assert runtime.policy._act.__wrapped__._cache_size() - compiled <= 2


def test_the_policy_object_gives_the_simulator_runtime_chunks(runtime, tiny_checkpoint):
    """`inference.Policy` in its one-robot form (free-text instruction, one raw frame, the proprio vector) gives
    the chunks the simulator's runtime gives an env on the same observations and rng, and the env's actions
    are its first action in the env's convention. (Batch invariance: test_same_actions_for_one_env_or_96.)"""
    from anchorvla_jax.inference.policy import Policy
    from anchorvla_jax.sim import tasks as tasks_lib

    robot = Policy.from_checkpoint(tiny_checkpoint)
    keys = _keys(1, 8)
    memory = runtime.initial_memory(np.array([1]), keys)
    robot.reset(tasks_lib.INSTRUCTIONS[1], rng=keys[0])
    for call in range(3):
        obs = _observation(1, seed=40 + call)
        actions, memory, chunk = runtime.act_with_chunk(obs, memory)
        out = robot.act({"images": {"image_0": obs["image"][0]}, "state": obs["state"][0]})
        assert out["actions"].shape == (1, 7) and out["action_chunk"].shape == (5, 7)
        np.testing.assert_allclose(out["action_chunk"], np.asarray(chunk[0]), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(rt.bridge_to_env_action(jnp.asarray(out["actions"]))),
                                   np.asarray(actions[0]), rtol=1e-5, atol=1e-6)
    assert not np.allclose(out["action_chunk"], 0.0)


def test_cached_anchor_embeddings_and_prefix_equal_the_full_pass(runtime, tiny_checkpoint):
    """The default runtime caches the anchor's ViT embeddings and the decoder's pass up to the anchor; over
    three calls it gives the chunks of a runtime that caches only the embeddings and of one that caches
    nothing."""
    embeddings_only = rt.PolicyRuntime.from_checkpoint(tiny_checkpoint, PolicyOptions(cache_anchor_prefix=False))
    uncached = rt.PolicyRuntime.from_checkpoint(tiny_checkpoint, PolicyOptions(cache_anchor_embeddings=False))
    assert runtime.policy.caches_anchor and runtime.policy.caches_prefix and runtime.describe()["anchor_prefix_cached"]
    assert embeddings_only.policy.caches_anchor and not embeddings_only.policy.caches_prefix
    assert not uncached.policy.caches_anchor and not uncached.policy.caches_prefix
    tasks = np.array([0, 3])
    runtimes = (runtime, embeddings_only, uncached)
    memories = [r.initial_memory(tasks, _keys(2, 5)) for r in runtimes]
    for call in range(3):
        obs = _observation(2, seed=20 + call)
        chunks = []
        for i, r in enumerate(runtimes):
            _, memories[i], chunk = r.act_with_chunk(obs, memories[i])
            chunks.append(np.asarray(chunk))
        np.testing.assert_allclose(chunks[0], chunks[2], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(chunks[1], chunks[2], rtol=1e-4, atol=1e-5)
    # The prefix was taken at the first call and kept: its hidden states are not the zeros it started from.
    assert float(jnp.abs(memories[0]["anchor_prefix"]["hidden"]).max()) > 0.1
    # eval.py's switch reaches the runtime.
    from anchorvla_jax.evaluation import cli
    for flags, cached in (([], True), (["--no-anchor-cache"], False)):
        built = cli.build_policy(cli.parse_args(["--checkpoint", str(tiny_checkpoint), *flags]))
        assert built.policy.caches_anchor is cached and built.policy.caches_prefix is cached


def test_anchor_is_the_first_frame_unless_refreshed(tiny_checkpoint):
    """With a refresh threshold, an env whose frame drifted far from its anchor takes the new frame; one that
    stayed near keeps its first frame (the fixed-anchor case is checked in test_same_actions_for_one_env_or_96)."""
    refresh = rt.PolicyRuntime.from_checkpoint(tiny_checkpoint, PolicyOptions(anchor_refresh_threshold=40.0))
    first = _observation(2, seed=1)
    later = _observation(2, seed=2)  # independent uniform images differ by ~85 on average
    later["image"][1] = np.clip(first["image"][1].astype(int) + 5, 0, 255).astype(np.uint8)  # drift 5 < 40
    # The same refreshes without any cache: the cached embeddings and prefix follow the refreshed anchor.
    uncached = rt.PolicyRuntime.from_checkpoint(
        tiny_checkpoint, PolicyOptions(anchor_refresh_threshold=40.0, cache_anchor_embeddings=False))
    mem = refresh.initial_memory(np.array([0, 1]), _keys(2, 0))
    mem_uncached = uncached.initial_memory(np.array([0, 1]), _keys(2, 0))
    for obs in (first, later, first):
        _, mem_uncached, chunk_uncached = uncached.act_with_chunk(obs, mem_uncached)
        _, mem, chunk = refresh.act_with_chunk(obs, mem)
        np.testing.assert_allclose(np.asarray(chunk), np.asarray(chunk_uncached), rtol=1e-4, atol=1e-5)
        if obs is first and int(mem["step"][0]) == 1:
            np.testing.assert_array_equal(np.asarray(mem["anchor"][:, 0]), first["image"])
        if obs is later:
            np.testing.assert_array_equal(np.asarray(mem["anchor"][0, 0]), later["image"][0])
            np.testing.assert_array_equal(np.asarray(mem["anchor"][1, 0]), first["image"][1])
            np.testing.assert_array_equal(np.asarray(mem["anchor_refreshes"]), [1, 0])
    # The third call's frame is far from env 0's new anchor again: a second refresh there.
    np.testing.assert_array_equal(np.asarray(mem["anchor_refreshes"]), [2, 0])


def test_execute_k_actions_and_temporal_ensembling(tiny_checkpoint):
    k3 = rt.PolicyRuntime.from_checkpoint(tiny_checkpoint, PolicyOptions(execute_steps=3))
    obs = _observation(2, seed=4)
    actions, _, chunk = k3.act_with_chunk(obs, k3.initial_memory(np.array([0, 1]), _keys(2, 1)))
    assert actions.shape == (2, 3, 7)
    np.testing.assert_allclose(np.asarray(actions), np.asarray(rt.bridge_to_env_action(chunk[:, :3])), atol=1e-6)
    ens = rt.PolicyRuntime.from_checkpoint(tiny_checkpoint, PolicyOptions(temporal_ensemble=True, ensemble_weight=0.5))
    mem = ens.initial_memory(np.array([0, 1]), _keys(2, 1))
    _, mem, c0 = ens.act_with_chunk(obs, mem)
    a1, mem, c1 = ens.act_with_chunk(_observation(2, seed=5), mem)
    # step 1: the chunk of call 0 (age 1, weight e^0.5) predicted c0[:, 1], the new chunk (age 0) c1[:, 0]
    w_old, w_new = np.exp(0.5), 1.0
    expected = (w_old * np.asarray(c0[:, 1]) + w_new * np.asarray(c1[:, 0])) / (w_old + w_new)
    np.testing.assert_allclose(np.asarray(a1[:, 0]), np.asarray(rt.bridge_to_env_action(jnp.asarray(expected))),
                               atol=1e-5)
    with pytest.raises(ValueError, match="execute_steps=1"):
        PolicyOptions(temporal_ensemble=True, execute_steps=2)


def test_action_conventions_invert_the_demonstration_writer():
    rng = np.random.default_rng(0)
    env_actions = np.concatenate([rng.normal(0, 0.01, (16, 3)), rng.normal(0, 0.15, (16, 3)),
                                  np.where(rng.random((16, 1)) > 0.5, 1.0, -1.0)], axis=1).astype(np.float32)
    data_actions = collect.bridge_action(env_actions)  # axis-angle -> rpy, gripper -> 1 open / 0 closed
    np.testing.assert_allclose(np.asarray(rt.bridge_to_env_action(jnp.asarray(data_actions))), env_actions, atol=2e-5)
    stats = {"q01": [-1.0, 0.0, 2.0], "q99": [1.0, 4.0, 2.0]}
    x = np.array([[0.3, 1.5, 2.0]], np.float32)
    normed = stats_lib.normalize(jnp.asarray(x), stats, "bounds_q99", xp=jnp)
    np.testing.assert_allclose(np.asarray(stats_lib.unnormalize(normed, stats, "bounds_q99", xp=jnp)), x, atol=1e-6)
    np.testing.assert_allclose(np.asarray(normed), stats_lib.normalize(x, stats, "bounds_q99"))  # one formula


def test_eval_takes_a_policy_export_as_its_checkpoint(runtime, tiny_checkpoint, tmp_path, capsys):
    """`eval.py --checkpoint <export dir>`: the exported policy acts as the training checkpoint does; --step and
    --tokenizer, which an export cannot honour, are refused."""
    from anchorvla_jax.evaluation import cli
    from anchorvla_jax.inference.policy import Policy

    directory = Policy.from_checkpoint(tiny_checkpoint).export(tmp_path / "export")
    exported = cli.build_policy(cli.parse_args(["--checkpoint", str(directory)]))
    assert exported.describe()["checkpoint"] == str(directory)
    keys = _keys(2, 3)
    obs = _observation(2, seed=5)
    got = exported.act_with_chunk(obs, exported.initial_memory(np.array([0, 3]), keys))[2]
    want = runtime.act_with_chunk(obs, runtime.initial_memory(np.array([0, 3]), keys))[2]
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    with pytest.raises(SystemExit):
        cli.parse_args(["--checkpoint", str(directory), "--step", "3"])
    assert "--step with --checkpoint" in capsys.readouterr().err
