"""Every experiment file in configs/ runs: shrunk to tiny sizes (every switch kept), it builds its training
setup (its own optimizer too), and its optimizer step and its `inference.Policy` call are traced abstractly
(`jax.eval_shape`: every shape, dtype and code path of the graph, no compile), so no config can break silently.

Compiling dominates on CPU (21 programs took 217 s in CI), so only the file in `COMPILED` - the one whose
graph differs most from the rest (several cameras, non-square images, 12-d joints, chunk 50) - also takes a
real step and acts once. The embedded default (configs/sim_tiny.py) compiles and
runs end to end in test_run. The compiled files' parameters come from `timing_params` (the init's tree, not
compiled), the others' are shapes and dtypes alone."""

from __future__ import annotations

import json
import pathlib
import time

import jax
import numpy as np

from anchorvla_jax.inference.checkpoints import PolicyBundle, pick_statistics
from anchorvla_jax.inference.policy import Policy, PolicyOptions
from anchorvla_jax.models import policy as P
from anchorvla_jax.models import random_params
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import setup
from anchorvla_jax.training.train_step import init_train_state, make_train_step

ROOT = pathlib.Path(__file__).resolve().parents[2]
CONFIGS = sorted(p for p in (ROOT / "configs").glob("*.py") if not p.name.startswith("_"))
INFERENCE_ONLY = ("spatial_encoder_at_inference",)
COMPILED = ("xlerobot_anchor4d",)


def robot_store(root: pathlib.Path, cameras: tuple[str, ...], state_dim: int, action_dim: int) -> str:
    """A tiny store of the config's cameras and dimensions (the xLerobot layout: 3 cameras, 12-d joints), as
    tests/data builds one; reused when it exists."""
    from anchorvla_jax.data import convert, rlds_writer
    from anchorvla_jax.data.standardize import StandardizeConfig

    store = root / f"store_{'_'.join(cameras)}_{state_dim}_{action_dim}"
    if not (store / "store.json").exists():
        rng = np.random.default_rng(0)
        episodes = []
        for i in range(2):
            observation = {camera: rng.integers(0, 256, (6, 40, 64, 3), dtype=np.uint8) for camera in cameras}
            observation["state"] = rng.uniform(-1, 1, (6, state_dim)).astype(np.float32)
            episodes.append({"steps": {"observation": observation, "language_instruction": f"task {i}",
                                       "action": rng.uniform(-1, 1, (6, action_dim)).astype(np.float32)}})
        source = rlds_writer.write_rlds_dataset(episodes, root / f"rlds_{store.name}", "robot", "train",
                                                camera_names=cameras, state_dim=state_dim, action_dim=action_dim)
        options = convert.ConvertOptions(cameras=cameras, standardize=StandardizeConfig.joint_space())
        convert.convert_dataset(source, store, options, progress=False)
    return str(store)


def shrink(c, workdir: str, store_dir: str):
    """The smallest sizes with every switch of the model kept (variant, injection, anchor format, proprio, SE
    trainability and use at inference, diffusion steps)."""
    m = c.model
    config_lib.use_tiny_sizes(m)
    m.dtype, m.attention_impl, m.image_size = "float32", "xla", 28  # one merged token per image
    m.image_width = 56 if m.image_width else 0  # non-square stays non-square
    m.vlm.update(scan=False, remat="none")
    m.spatial_encoder.update(depth=2, intermediate_layers=(0, 1), scan=False, remat="none")
    m.head.update(depth=2, scan=False, remat="none")
    if m.head.cross_attention_layers:
        m.head.cross_attention_layers = (0, 1)
    for key in ("checkpoint_path",) + config_lib.COMPONENT_INIT_KEYS:
        c.init[key] = ""
    c.tokenizer = ""
    c.data.sim_demos.enabled = False
    if tuple(c.data.cameras) != ("image_0",) or (m.state_dim, m.action_dim) != (7, 7):
        store_dir = robot_store(pathlib.Path(workdir).parent, tuple(c.data.cameras), m.state_dim, m.action_dim)
    c.data.datasets = [dict(store_dir=store_dir, split="train", weight=1.0, name="synthetic")]
    c.data.update(num_threads=1, prefetch_batches=1, worker_count=0)
    c.train.update(workdir=workdir, total_steps=2, global_batch_size=2, grad_accum_steps=1, progress_bar=False,
                   tensorboard=False, async_checkpoints=False)
    c.mesh.update(data=-1, fsdp=1, tensor=1)
    return c


def one_optimizer(c):
    """The optimizer section made the same for every file (constant learning rate, no clipping, no extra frozen
    groups): optimizer structure is a constant of the compiled step, and the optimizer's code paths are
    tested in test_optimizer; each file's own section is built (not compiled) before this replaces it."""
    o = c.optimizer
    o.update(learning_rate=1e-4, schedule="constant", warmup_fraction=0.0, final_lr_fraction=0.0, weight_decay=0.01,
             grad_clip_norm=None, mu_dtype="float32", frozen=(), unfrozen=())
    return c


def graph_keys(c) -> tuple[str, str]:
    model = config_lib.model_dict(c)
    train_model = {k: v for k, v in model.items() if k not in INFERENCE_ONLY}
    optimizer = json.loads(c.optimizer.to_json_best_effort())
    return json.dumps([train_model, optimizer], sort_keys=True), json.dumps(model, sort_keys=True)


# The step compiles with XLA's backend optimisation off (about a third less compile time; last-bit numerics).
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def test_every_config_trains_one_step_and_acts_once(store_dir, tmp_root):
    traced: set[str] = set()
    agents: dict[str, Policy] = {}
    timings = {}
    for path in CONFIGS:
        start = time.perf_counter()
        c = shrink(config_lib.from_file(path), str(tmp_root / "configs" / path.stem), store_dir)
        setup.build(c, batches=iter(()), stats={})  # the file's own optimizer: schedule, clipping, frozen groups
        train_setup, _ = setup.build(one_optimizer(c))
        policy = config_lib.policy_config(c.model)
        train_key, act_key = graph_keys(c)
        run = path.stem in COMPILED
        model = P.AnchorVLA4D(policy)
        if run:  # the initial parameters without compiling the model's init (same tree, shapes and dtypes)
            state = init_train_state(random_params.timing_params(model, seed=0), train_setup.tx, jax.random.PRNGKey(0))
        else:  # shapes and dtypes alone (filling the tiny tree's values takes seconds per file)
            state = jax.eval_shape(lambda p: init_train_state(p, train_setup.tx, jax.random.PRNGKey(0)),
                                   P.abstract_params(model, boxed=False))
        host = next(train_setup.batches)
        batch = train_setup.to_device(host)
        step = make_train_step(train_setup.loss_fn, train_setup.tx, train_setup.labels)
        if train_key not in traced:
            shapes = jax.eval_shape(step, state, batch)
            assert shapes[1]["loss"].shape == () and shapes[1]["loss"].dtype == np.float32, path.name
            traced.add(train_key)
        if run:
            state, metrics = jax.jit(step, compiler_options=FAST_COMPILE)(state, batch)
            assert int(state.step) == 1 and np.isfinite(float(metrics["loss"])), path.name

        agent = agents.get(act_key)
        if agent is None:
            statistics = pick_statistics(train_setup.meta["normalization_stats"], None)
            options = PolicyOptions(cache_anchor_embeddings=False, cache_anchor_prefix=False)
            agent = agents[act_key] = Policy(PolicyBundle(c, state.params, statistics, path.name), options)
        agent.params = state.params  # this file's parameters, through the call built for its twin
        memory = agent.start_episodes(list(host["instruction"]), jax.random.split(jax.random.PRNGKey(1), 2))
        frames = np.asarray(host["current_image"])
        frames = frames[:, None] if frames.ndim == 4 else frames  # (B, cameras, H, W, 3)
        images = {camera: frames[:, k] for k, camera in enumerate(c.data.cameras)}
        observation = {"images": images, "state": np.asarray(host["state"])}
        if run:
            out, _ = agent.act_batch(observation, memory)
            actions = np.asarray(out["actions"])
            assert np.isfinite(actions).all(), path.name
        else:  # the jitted call's own function, traced on the checked and resized inputs it would be given
            actions, _, _ = jax.eval_shape(agent._act_core, agent.params, *agent.model_inputs(observation, memory),
                                           memory)
        assert actions.shape == (2, 1, c.model.action_dim), path.name
        timings[path.stem] = round(time.perf_counter() - start, 1)
    print(f"{len(CONFIGS)} configs, {len(traced)} train graphs traced, {len(COMPILED)} compiled: {timings}")
    assert len(timings) == len(CONFIGS) >= 17 and set(COMPILED) <= set(timings)
