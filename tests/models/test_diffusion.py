"""Parity of the DDPM / DDIM schedules, steps and loops with diffusers (float32, 1e-6)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

from anchorvla_jax.models import diffusion as D  # noqa: E402

SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
TRAIN_STEPS = (10, 100, 1000)
TOL = 1e-6
SHAPE = (3, 5, 7)  # batch, horizon, action_dim


def _config(beta_schedule, num_train, **kw):
    return D.DiffusionConfig(num_train_timesteps=num_train, beta_schedule=beta_schedule, **kw)


def _torch_scheduler(kind, beta_schedule, num_train, **kw):
    cls = diffusers.DDIMScheduler if kind == "ddim" else diffusers.DDPMScheduler
    return cls(num_train_timesteps=num_train, beta_schedule=beta_schedule, **kw)


def _max_err(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def _scaled_err(a, b):
    """max |a - b| / max(1, |b|): absolute below magnitude 1, relative above (float32 spacing grows with |b|;
    unclipped x0 estimates reach ~300, where one float32 ulp is 3e-5)."""
    b = np.asarray(b, np.float64)
    return float(np.max(np.abs(np.asarray(a, np.float64) - b) / np.maximum(1.0, np.abs(b))))


@pytest.mark.parametrize("beta_schedule,num_train", list(itertools.product(SCHEDULES, TRAIN_STEPS)))
def test_schedule_arrays_and_add_noise(beta_schedule, num_train):
    schedule = D.make_schedule(_config(beta_schedule, num_train))
    rng = np.random.default_rng(num_train)
    x0 = rng.standard_normal(SHAPE).astype(np.float32)
    noise = rng.standard_normal(SHAPE).astype(np.float32)
    t = np.array([0, num_train // 2, num_train - 1], np.int64)
    for kind in ("ddim", "ddpm"):
        ref = _torch_scheduler(kind, beta_schedule, num_train)
        assert _max_err(schedule.betas, ref.betas.numpy()) < TOL
        assert _max_err(schedule.alphas_cumprod, ref.alphas_cumprod.numpy()) < TOL
        ours = D.add_noise(schedule, jnp.asarray(x0), jnp.asarray(noise), jnp.asarray(t))
        theirs = ref.add_noise(torch.from_numpy(x0), torch.from_numpy(noise), torch.from_numpy(t)).numpy()
        assert _max_err(ours, theirs) < TOL
    v_ref = diffusers.DDPMScheduler(num_train_timesteps=num_train, beta_schedule=beta_schedule).get_velocity(
        torch.from_numpy(x0), torch.from_numpy(noise), torch.from_numpy(t)
    )
    assert _max_err(D.get_velocity(schedule, jnp.asarray(x0), jnp.asarray(noise), jnp.asarray(t)), v_ref.numpy()) < TOL


def test_reference_table_squaredcos_t10():
    """REFERENCE 1.11's derived values for AV's scheduler (T = 10, squaredcos_cap_v2)."""
    schedule = D.make_schedule(D.DiffusionConfig.reference())
    beta = [0.02791, 0.07549, 0.1244, 0.17719, 0.23728, 0.30988, 0.404, 0.537, 0.74383, 0.999]
    abar = [0.9721, 0.8987, 0.7869, 0.6475, 0.4938, 0.3408, 0.2031, 0.09405, 0.02409, 2.409e-5]
    sqrt_abar = [0.9859, 0.9480, 0.8871, 0.8047, 0.7027, 0.5838, 0.4507, 0.3067, 0.1552, 0.0049]
    sqrt_1m = [0.1671, 0.3183, 0.4616, 0.5937, 0.7114, 0.8119, 0.8927, 0.9518, 0.9879, 1.0]
    np.testing.assert_allclose(schedule.betas, beta, rtol=2e-4)
    np.testing.assert_allclose(schedule.alphas_cumprod, abar, rtol=5e-4)
    np.testing.assert_allclose(schedule.sqrt_alphas_cumprod, sqrt_abar, rtol=3e-3)
    np.testing.assert_allclose(schedule.sqrt_one_minus_alphas_cumprod, sqrt_1m, atol=1e-4)
    np.testing.assert_array_equal(D.inference_timesteps(schedule.config), np.arange(9, -1, -1))
    assert float(schedule.final_alpha_cumprod) == 1.0


@pytest.mark.parametrize("spacing,steps_offset", [("leading", 0), ("leading", 1), ("trailing", 0), ("linspace", 0)])
@pytest.mark.parametrize("num_train,num_steps", [(10, 10), (100, 10), (1000, 50), (1000, 7)])
def test_inference_timesteps(spacing, steps_offset, num_train, num_steps):
    config = _config("linear", num_train, timestep_spacing=spacing, steps_offset=steps_offset)
    for kind in ("ddim", "ddpm"):
        ref = _torch_scheduler(kind, "linear", num_train, timestep_spacing=spacing, steps_offset=steps_offset)
        ref.set_timesteps(num_steps)
        np.testing.assert_array_equal(D.inference_timesteps(config, num_steps), ref.timesteps.numpy())


@jax.jit
def _all_steps(schedule, out, t, prev_ddim, prev_ddpm, x, z_ddim, z_ddpm):
    """DDIM (eta 0 and 0.7) and DDPM steps, one sample per timestep (batch = timesteps), in one compile."""
    ddim0, x0 = D.ddim_step(schedule, out, t, prev_ddim, x)
    ddim7, _ = D.ddim_step(schedule, out, t, prev_ddim, x, eta=0.7, variance_noise=z_ddim)
    ddpm, _ = D.ddpm_step(schedule, out, t, prev_ddpm, x, z_ddpm)
    return ddim0, x0, ddim7, ddpm


EPSILON_AV = dict(prediction_type="epsilon", clip_sample=True, set_alpha_to_one=True)
OTHER_CASES = [
    dict(prediction_type="sample", clip_sample=False, set_alpha_to_one=False),
    dict(prediction_type="v_prediction", clip_sample=True, set_alpha_to_one=False, clip_sample_range=0.5),
    dict(prediction_type="epsilon", clip_sample=False, set_alpha_to_one=False),
]
# steps_offset shifts the timesteps up by one, so it needs T > the largest leading timestep + 1 (not T = 10).
OFFSET_CASE = dict(prediction_type="epsilon", clip_sample=True, set_alpha_to_one=True, steps_offset=1)


@pytest.mark.parametrize(
    "beta_schedule,num_train,cases",
    [(s, t, [EPSILON_AV]) for s in SCHEDULES for t in TRAIN_STEPS]
    + [("squaredcos_cap_v2", 10, OTHER_CASES), ("linear", 1000, OTHER_CASES + [OFFSET_CASE])],
)
def test_single_steps(beta_schedule, num_train, cases):
    """Every step of a 10-step run, DDIM (eta 0 and 0.7) and DDPM: AV's epsilon setting for every schedule and T;
    sample / v prediction, clip off, alpha-bar final = abar_0 and steps_offset on two of them."""
    rng = np.random.default_rng(7)
    for case in cases:
        schedule = D.make_schedule(_config(beta_schedule, num_train, **case))
        ddim = _torch_scheduler("ddim", beta_schedule, num_train, **case)
        ddpm = _torch_scheduler("ddpm", beta_schedule, num_train, **{k: v for k, v in case.items()
                                                                       if k != "set_alpha_to_one"})
        ddim.set_timesteps(10)
        ddpm.set_timesteps(10)
        timesteps = D.inference_timesteps(schedule.config, 10)
        n = len(timesteps)
        x, out, z = (rng.standard_normal((n, *SHAPE[1:])).astype(np.float32) for _ in range(3))
        # DDPM draws its noise with randn on the generator; draw the same numbers for our step.
        z_ddpm = np.stack([torch.randn(SHAPE[1:], generator=torch.Generator().manual_seed(int(t))).numpy()
                           if t > 0 else np.zeros(SHAPE[1:], np.float32) for t in timesteps])
        ours = _all_steps(schedule, out, timesteps, D.previous_timesteps(schedule.config, timesteps, "ddim"),
                          D.previous_timesteps(schedule.config, timesteps, "ddpm"), x, z, z_ddpm)
        for i, t in enumerate(timesteps):
            tx, to, tz = (torch.from_numpy(a[i : i + 1]) for a in (x, out, z))
            ref0 = ddim.step(to, int(t), tx)
            ref7 = ddim.step(to, int(t), tx, eta=0.7, variance_noise=tz)
            ref_p = ddpm.step(to, int(t), tx, generator=torch.Generator().manual_seed(int(t)))
            # x0_hat divides by sqrt(abar_t) (0.016 at t = 900 of 1000), which magnifies one-ulp differences of
            # the numerator (XLA fuses it into an FMA); it is an intermediate, so 1e-5 here.
            assert _scaled_err(ours[1][i], ref0.pred_original_sample.numpy()[0]) < 10 * TOL, (case, t, "x0")
            assert _scaled_err(ours[0][i], ref0.prev_sample.numpy()[0]) < TOL, (case, t, "ddim eta 0")
            assert _scaled_err(ours[2][i], ref7.prev_sample.numpy()[0]) < TOL, (case, t, "ddim eta 0.7")
            assert _scaled_err(ours[3][i], ref_p.prev_sample.numpy()[0]) < TOL, (case, t, "ddpm")


@jax.jit
def _eps(x, t, num_train):
    """The deterministic "noise prediction" both loops are driven by: eps = tanh(0.3 x + t / T)."""
    return jnp.tanh(x * 0.3 + t[:, None, None].astype(jnp.float32) / num_train)


def _diffusers_loop(sampler, beta_schedule, num_train, num_steps, x_T, torch_dtype, config_kw):
    """diffusers' loop driven by `_eps`; returns the final sample and the noise each DDPM step drew."""
    ref = _torch_scheduler(sampler, beta_schedule, num_train, **config_kw)
    ref.set_timesteps(num_steps)
    generator = torch.Generator().manual_seed(0)
    replay = torch.Generator().manual_seed(0)
    x = torch.from_numpy(x_T).to(torch_dtype)
    step_noise = []
    for t in ref.timesteps:
        t_batch = np.full((SHAPE[0],), int(t), np.int32)
        eps = np.array(_eps(x.numpy().astype(np.float32), t_batch, float(num_train)))
        model_out = torch.from_numpy(eps).to(torch_dtype)
        if sampler == "ddim":
            x = ref.step(model_out, int(t), x).prev_sample
            step_noise.append(np.zeros(SHAPE, np.float32))
        else:
            z = torch.randn(SHAPE, generator=replay) if int(t) > 0 else torch.zeros(SHAPE)
            step_noise.append(z.numpy())
            x = ref.step(model_out, int(t), x, generator=generator).prev_sample
    return x.numpy(), np.stack(step_noise)


@pytest.mark.parametrize(
    "beta_schedule,num_train,num_steps",
    [(s, t, n) for s in SCHEDULES for t in TRAIN_STEPS for n in (10, 50) if n <= t],
)
def test_whole_loops(beta_schedule, num_train, num_steps):
    """10- and 50-step DDIM (eta 0) and DDPM loops under AV's clip/alpha settings, same eps function and noise.

    XLA's CPU code (it fuses a*b + c into FMAs, one rounding fewer than torch) and torch differ by ~1 ulp per step,
    and each step multiplies earlier differences by up to sqrt(abar_prev / abar_t); how much fusing happens depends
    on the CPU (a 10-step linear-1000 DDIM loop agreed to 1e-6 on the CI machines of 2026-12 and differed by 1.25e-6
    on an AMD EPYC VM on 2026-12-24). So the loops must agree to 3e-6, and a float64 diffusers run must show that our
    float32 loop is no further from the exact answer than diffusers' own float32 loop is (x1.5 + 1e-6): the accuracy
    criterion, which does not depend on the CPU.
    """
    kw = dict(clip_sample=True, set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")
    x_T = np.random.default_rng(num_train + num_steps).standard_normal(SHAPE).astype(np.float32)

    def denoise(x, t):
        return _eps(x, t, float(num_train))

    for sampler in ("ddim", "ddpm"):
        config_kw = dict(kw) if sampler == "ddim" else {k: v for k, v in kw.items() if k != "set_alpha_to_one"}
        theirs, step_noise = _diffusers_loop(
            sampler, beta_schedule, num_train, num_steps, x_T, torch.float32, config_kw
        )
        schedule = D.make_schedule(D.DiffusionConfig(num_train_timesteps=num_train, beta_schedule=beta_schedule,
                                                     sampler=sampler, num_inference_steps=num_steps, **kw))
        ours = _loop_jit(schedule, denoise, x_T, step_noise)
        err = _max_err(ours, theirs)
        assert err < 3 * TOL, (sampler, err)
        exact, _ = _diffusers_loop(sampler, beta_schedule, num_train, num_steps, x_T, torch.float64, config_kw)
        assert _max_err(ours, exact) <= 1.5 * _max_err(theirs, exact) + TOL, (sampler, err)


_loop_jit = jax.jit(D.sample_loop, static_argnums=(1,))


def test_sample_runs_in_one_jit_with_closed_over_conditioning():
    """`sample` inside jit: a conditioning array closed over by denoise_fn, reproducible from the rng."""
    schedule = D.make_schedule(D.DiffusionConfig.reference())
    cond = jnp.linspace(-1.0, 1.0, 7)

    @jax.jit
    def run(rng, cond):
        def denoise(x, t):
            return jnp.tanh(x * 0.3 + cond + t[:, None, None] / 10.0)

        return D.sample(schedule, denoise, (2, 5, 7), rng)

    a = run(jax.random.key(0), cond)
    b = run(jax.random.key(0), cond)
    c = run(jax.random.key(0), cond * 0.5)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (2, 5, 7) and np.all(np.isfinite(a))
    assert not np.allclose(a, c)
    # clip_sample bounds every x0_hat, so the final DDIM sample (prev alpha-bar = 1 at t = 0) lies in [-1, 1].
    assert np.all(np.abs(a) <= 1.0 + 1e-6)


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_unrolled_loop_equals_the_scanned_one(sampler):
    schedule = D.make_schedule(D.DiffusionConfig.reference(sampler=sampler))
    x_T = jax.random.normal(jax.random.key(1), (2, 5, 7))
    noise = jax.random.normal(jax.random.key(2), (10, 2, 5, 7))

    def denoise(x, t):
        return jnp.tanh(x * 0.3 + t[:, None, None] / 10.0)

    scanned_fn = jax.jit(lambda x, n: D.sample_loop(schedule, denoise, x, n))
    assert "while" in scanned_fn.lower(x_T, noise).as_text()
    scanned = scanned_fn(x_T, noise)
    unrolled_fn = jax.jit(lambda x, n: D.sample_loop(schedule, denoise, x, n, unroll=True))
    assert "while" not in unrolled_fn.lower(x_T, noise).as_text()
    np.testing.assert_allclose(np.asarray(unrolled_fn(x_T, noise)), np.asarray(scanned), rtol=1e-6, atol=1e-6)


def test_training_target_and_errors():
    schedule = D.make_schedule(D.DiffusionConfig.reference(prediction_type="v_prediction"))
    x0, noise, t = jnp.ones((2, 5, 7)), jnp.full((2, 5, 7), 0.5), jnp.array([0, 9])
    np.testing.assert_allclose(D.training_target(schedule, x0, noise, t), D.get_velocity(schedule, x0, noise, t))
    with pytest.raises(ValueError, match="beta_schedule"):
        D.DiffusionConfig(beta_schedule="cosine")
    with pytest.raises(ValueError, match="step_noise"):
        D.sample_loop(D.make_schedule(D.DiffusionConfig.reference(sampler="ddpm")), lambda x, t: x, x0)
