"""DDPM / DDIM noise schedules, forward noising, reverse steps and a jit-friendly sampling loop.

The numerics follow `diffusers.DDPMScheduler` and `diffusers.DDIMScheduler` (the reference trains and samples
with `DDIMScheduler`, REFERENCE 1.11): the schedule arrays are built on the host in float64 from betas rounded
to float32 exactly as diffusers stores them, and cast once; every step recomputes its coefficients from
`alphas_cumprod` in the compute dtype in the same order as diffusers does, so steps and loops agree with
diffusers to float32 rounding (1e-6; 3e-6 over 50 steps, where XLA's fused multiply-adds differ from torch by
one ulp per step).

Everything here is a pure function of a `NoiseSchedule` (a pytree: arrays are leaves, the config is static),
so the same schedule object can be closed over or passed through `jit`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")
TIMESTEP_SPACINGS = ("leading", "trailing", "linspace")
SAMPLERS = ("ddim", "ddpm")
DDPM_VARIANCE_TYPES = ("fixed_small", "fixed_small_log", "fixed_large")


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """Scheduler settings with the names and defaults diffusers uses; `reference()` is AV's DDIM setting."""

    num_train_timesteps: int = 1000
    beta_schedule: str = "linear"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    # DDIM only: the "previous" alpha-bar after the last step is 1.0 (True) or alphas_cumprod[0] (False).
    # DDPM always uses 1.0, as diffusers does.
    set_alpha_to_one: bool = True
    steps_offset: int = 0
    prediction_type: str = "epsilon"
    timestep_spacing: str = "leading"
    # Sampling: which reverse step the `sample` loop uses, its step count, and DDIM's eta.
    sampler: str = "ddim"
    num_inference_steps: int = 10
    eta: float = 0.0
    ddpm_variance_type: str = "fixed_small"

    def __post_init__(self):
        checks = [
            ("beta_schedule", self.beta_schedule, BETA_SCHEDULES),
            ("prediction_type", self.prediction_type, PREDICTION_TYPES),
            ("timestep_spacing", self.timestep_spacing, TIMESTEP_SPACINGS),
            ("sampler", self.sampler, SAMPLERS),
            ("ddpm_variance_type", self.ddpm_variance_type, DDPM_VARIANCE_TYPES),
        ]
        for name, value, allowed in checks:
            if value not in allowed:
                raise ValueError(f"DiffusionConfig.{name} must be one of {allowed}, got {value!r}")
        if self.num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be >= 1, got {self.num_train_timesteps}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps must be in [1, num_train_timesteps={self.num_train_timesteps}], "
                f"got {self.num_inference_steps}"
            )

    @classmethod
    def reference(cls, **overrides) -> "DiffusionConfig":
        """AnchorVLA4D's scheduler (REFERENCE 1.11): DDIM, 10 train / 10 inference steps, squaredcos_cap_v2."""
        base = dict(
            num_train_timesteps=10,
            beta_schedule="squaredcos_cap_v2",
            clip_sample=True,
            set_alpha_to_one=True,
            steps_offset=0,
            prediction_type="epsilon",
            timestep_spacing="leading",
            sampler="ddim",
            num_inference_steps=10,
            eta=0.0,
        )
        base.update(overrides)
        return cls(**base)


def _linspace_float32(start: float, end: float, num: int) -> np.ndarray:
    """`torch.linspace(start, end, num, dtype=float32)` bit for bit.

    torch forms a float32 step and evaluates start + i*step on the first half and end - (num-1-i)*step on the
    second, each with one rounding (a fused multiply-add); float64 holds the float32 product exactly, so
    evaluating in float64 and rounding once reproduces it.
    """
    start32, end32 = np.float32(start), np.float32(end)
    if num == 1:
        return np.array([start32], np.float32)
    step = np.float32((end32 - start32) / np.float32(num - 1))
    i = np.arange(num, dtype=np.float64)
    low = np.float64(start32) + np.float64(step) * i
    high = np.float64(end32) - np.float64(step) * (num - 1 - i)
    return np.where(i < num // 2, low, high).astype(np.float32)


def betas_float64(config: DiffusionConfig) -> np.ndarray:
    """The beta schedule in float64 with diffusers' formulas (linspace in beta or sqrt(beta); capped cosine)."""
    num = config.num_train_timesteps
    if config.beta_schedule == "linear":
        return np.linspace(config.beta_start, config.beta_end, num, dtype=np.float64)
    if config.beta_schedule == "scaled_linear":
        return np.linspace(config.beta_start**0.5, config.beta_end**0.5, num, dtype=np.float64) ** 2
    # squaredcos_cap_v2 (Nichol & Dhariwal): alpha_bar(s) = cos^2(((s + 0.008) / 1.008) * pi / 2), beta <= 0.999.
    def alpha_bar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    return np.array([min(1 - alpha_bar((i + 1) / num) / alpha_bar(i / num), 0.999) for i in range(num)], np.float64)


def betas_as_diffusers_stores_them(config: DiffusionConfig) -> np.ndarray:
    """diffusers keeps betas in float32: torch.linspace in float32 for the linear schedules, a float64 list cast
    to float32 for the cosine one. Rounding them the same way keeps our alphas_cumprod bit-identical."""
    num = config.num_train_timesteps
    if config.beta_schedule == "linear":
        return _linspace_float32(config.beta_start, config.beta_end, num)
    if config.beta_schedule == "scaled_linear":
        return np.square(_linspace_float32(config.beta_start**0.5, config.beta_end**0.5, num), dtype=np.float32)
    return betas_float64(config).astype(np.float32)


@flax.struct.dataclass
class NoiseSchedule:
    """Schedule arrays (pytree leaves) plus the static config they were built from."""

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    final_alpha_cumprod: jax.Array  # DDIM's alpha-bar "before" t=0
    config: DiffusionConfig = flax.struct.field(pytree_node=False)

    @property
    def num_train_timesteps(self) -> int:
        return self.config.num_train_timesteps


def make_schedule(config: DiffusionConfig, dtype=jnp.float32) -> NoiseSchedule:
    """Builds the schedule on the host and casts each array once to `dtype`.

    The betas are rounded to float32 as diffusers stores them, then everything downstream is float64: the
    cumulative product accumulates in float64 (torch's CPU cumprod accumulates in double too) and the square
    roots are taken before the single cast, so float32 schedules equal diffusers' bit for bit.
    """
    betas = betas_as_diffusers_stores_them(config).astype(np.float64)
    alphas = (1.0 - betas).astype(np.float32).astype(np.float64)
    alphas_cumprod = np.cumprod(alphas).astype(np.float32).astype(np.float64)
    final = 1.0 if config.set_alpha_to_one else alphas_cumprod[0]
    as_dev = lambda a: jnp.asarray(np.asarray(a, np.float64), dtype=dtype)  # noqa: E731
    return NoiseSchedule(
        betas=as_dev(betas),
        alphas=as_dev(alphas),
        alphas_cumprod=as_dev(alphas_cumprod),
        sqrt_alphas_cumprod=as_dev(np.sqrt(alphas_cumprod)),
        sqrt_one_minus_alphas_cumprod=as_dev(np.sqrt(1.0 - alphas_cumprod)),
        final_alpha_cumprod=as_dev(final),
        config=config,
    )


def inference_timesteps(config: DiffusionConfig, num_inference_steps: int | None = None) -> np.ndarray:
    """The descending timesteps of a sampling run (host numpy, int32), as diffusers' `set_timesteps` makes them."""
    num_train = config.num_train_timesteps
    n = config.num_inference_steps if num_inference_steps is None else num_inference_steps
    if not 1 <= n <= num_train:
        raise ValueError(f"num_inference_steps must be in [1, {num_train}], got {n}")
    if config.timestep_spacing == "linspace":
        ts = np.linspace(0, num_train - 1, n).round()[::-1].copy().astype(np.int64)
    elif config.timestep_spacing == "leading":
        ts = (np.arange(0, n) * (num_train // n)).round()[::-1].copy().astype(np.int64) + config.steps_offset
    else:  # trailing
        ts = np.round(np.arange(num_train, 0, -num_train / n)).astype(np.int64) - 1
    return ts.astype(np.int32)


def previous_timesteps(config: DiffusionConfig, timesteps: np.ndarray, sampler: str | None = None) -> np.ndarray:
    """The timestep each step moves to; negative means "past the end" (alpha-bar = final / 1.0).

    DDIM (diffusers) always uses t - T // n; DDPM uses the next entry of the timestep list, -1 after the last.
    """
    sampler = config.sampler if sampler is None else sampler
    timesteps = np.asarray(timesteps, np.int64)
    if sampler == "ddim":
        prev = timesteps - config.num_train_timesteps // len(timesteps)
    else:
        prev = np.concatenate([timesteps[1:], [-1]])
    return prev.astype(np.int32)


def _divide(numerator: jax.Array, denominator: jax.Array) -> jax.Array:
    """Correctly rounded numerator / denominator for a scalar or per-sample denominator.

    XLA's simplifier turns division by a broadcast value into multiplication by its reciprocal (two roundings).
    At t near T the x0 estimate divides by sqrt(abar_t) ~ 1e-2, so that extra rounding alone moved 10-step loops
    by ~1e-6 against diffusers; hiding the broadcast behind an optimization barrier keeps the true division.
    The arrays are action-chunk sized, so the cost is nil.
    """
    denominator = jnp.broadcast_to(denominator, jnp.broadcast_shapes(jnp.shape(numerator), jnp.shape(denominator)))
    return numerator / jax.lax.optimization_barrier(denominator)


def _per_sample(values: jax.Array, like: jax.Array) -> jax.Array:
    """Broadcasts a (batch,) or scalar coefficient over the trailing dims of `like`."""
    values = jnp.asarray(values)
    if values.ndim == 0:
        return values
    return values.reshape(values.shape + (1,) * (like.ndim - values.ndim))


def add_noise(schedule: NoiseSchedule, original: jax.Array, noise: jax.Array, timesteps: jax.Array) -> jax.Array:
    """Forward process q(x_t | x_0): sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps; `timesteps` scalar or (batch,)."""
    ac = schedule.alphas_cumprod.astype(original.dtype)[timesteps]
    sqrt_alpha = _per_sample(jnp.sqrt(ac), original)
    sqrt_one_minus_alpha = _per_sample(jnp.sqrt(1 - ac), original)
    return sqrt_alpha * original + sqrt_one_minus_alpha * noise


def get_velocity(schedule: NoiseSchedule, sample: jax.Array, noise: jax.Array, timesteps: jax.Array) -> jax.Array:
    """The v-prediction target sqrt(abar_t) eps - sqrt(1 - abar_t) x_0 (diffusers' `get_velocity`)."""
    ac = schedule.alphas_cumprod.astype(sample.dtype)[timesteps]
    return _per_sample(jnp.sqrt(ac), sample) * noise - _per_sample(jnp.sqrt(1 - ac), sample) * sample


def training_target(schedule: NoiseSchedule, sample: jax.Array, noise: jax.Array, timesteps: jax.Array) -> jax.Array:
    """What the denoiser is trained to output under the config's prediction type."""
    kind = schedule.config.prediction_type
    if kind == "epsilon":
        return noise
    if kind == "sample":
        return sample
    return get_velocity(schedule, sample, noise, timesteps)


def predict_original_and_epsilon(
    schedule: NoiseSchedule, model_output: jax.Array, timesteps: jax.Array, sample: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(x0_hat, eps_hat) from a model output of the config's prediction type, before any clipping."""
    ac = _per_sample(schedule.alphas_cumprod.astype(sample.dtype)[timesteps], sample)
    beta = 1 - ac
    kind = schedule.config.prediction_type
    if kind == "epsilon":
        return _divide(sample - jnp.sqrt(beta) * model_output, jnp.sqrt(ac)), model_output
    if kind == "sample":
        return model_output, _divide(sample - jnp.sqrt(ac) * model_output, jnp.sqrt(beta))
    return jnp.sqrt(ac) * sample - jnp.sqrt(beta) * model_output, jnp.sqrt(ac) * model_output + jnp.sqrt(beta) * sample


def _clip(schedule: NoiseSchedule, x0: jax.Array) -> jax.Array:
    if not schedule.config.clip_sample:
        return x0
    r = schedule.config.clip_sample_range
    return jnp.clip(x0, -r, r)


def _alpha_prev(schedule: NoiseSchedule, prev_timesteps: jax.Array, final: jax.Array, dtype) -> jax.Array:
    ac = schedule.alphas_cumprod.astype(dtype)
    prev_timesteps = jnp.asarray(prev_timesteps)
    return jnp.where(prev_timesteps >= 0, ac[jnp.maximum(prev_timesteps, 0)], final.astype(dtype))


def ddim_step(
    schedule: NoiseSchedule,
    model_output: jax.Array,
    timesteps: jax.Array,
    prev_timesteps: jax.Array,
    sample: jax.Array,
    *,
    eta: float = 0.0,
    variance_noise: jax.Array | None = None,
    use_clipped_model_output: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """One DDIM step x_t -> x_{prev}; returns (prev_sample, clipped x0_hat). eta > 0 needs `variance_noise`."""
    dtype = sample.dtype
    alpha_t = _per_sample(schedule.alphas_cumprod.astype(dtype)[timesteps], sample)
    alpha_prev = _per_sample(_alpha_prev(schedule, prev_timesteps, schedule.final_alpha_cumprod, dtype), sample)
    beta_t = 1 - alpha_t
    x0, eps = predict_original_and_epsilon(schedule, model_output, timesteps, sample)
    x0 = _clip(schedule, x0)
    if use_clipped_model_output:
        eps = _divide(sample - jnp.sqrt(alpha_t) * x0, jnp.sqrt(beta_t))
    prev = jnp.sqrt(alpha_prev) * x0
    if eta == 0.0:
        # std_dev_t = 0: diffusers still forms (1 - abar_prev - 0**2) ** 0.5, which equals (1 - abar_prev) ** 0.5.
        return prev + jnp.sqrt(1 - alpha_prev) * eps, x0
    variance = ((1 - alpha_prev) / beta_t) * (1 - alpha_t / alpha_prev)
    std_dev = eta * jnp.sqrt(variance)
    prev = prev + jnp.sqrt(1 - alpha_prev - std_dev**2) * eps
    if variance_noise is None:
        raise ValueError("ddim_step with eta > 0 needs variance_noise (a standard normal array shaped like sample)")
    return prev + std_dev * variance_noise, x0


def ddpm_step(
    schedule: NoiseSchedule,
    model_output: jax.Array,
    timesteps: jax.Array,
    prev_timesteps: jax.Array,
    sample: jax.Array,
    variance_noise: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """One DDPM ancestral step (posterior mean + sigma_t z, no noise at t = 0); returns (prev_sample, x0_hat)."""
    dtype = sample.dtype
    one = jnp.ones((), dtype)
    alpha_t = _per_sample(schedule.alphas_cumprod.astype(dtype)[timesteps], sample)
    alpha_prev = _per_sample(_alpha_prev(schedule, prev_timesteps, one, dtype), sample)
    beta_t = 1 - alpha_t
    beta_prev = 1 - alpha_prev
    current_alpha = alpha_t / alpha_prev
    current_beta = 1 - current_alpha
    x0, _ = predict_original_and_epsilon(schedule, model_output, timesteps, sample)
    x0 = _clip(schedule, x0)
    x0_coeff = (jnp.sqrt(alpha_prev) * current_beta) / beta_t
    sample_coeff = jnp.sqrt(current_alpha) * beta_prev / beta_t
    mean = x0_coeff * x0 + sample_coeff * sample

    variance = jnp.maximum((1 - alpha_prev) / (1 - alpha_t) * current_beta, 1e-20)
    kind = schedule.config.ddpm_variance_type
    if kind == "fixed_small":
        sigma = jnp.sqrt(variance)
    elif kind == "fixed_small_log":
        sigma = jnp.exp(0.5 * jnp.log(variance))
    else:  # fixed_large
        sigma = jnp.sqrt(current_beta)
    add = _per_sample(jnp.asarray(timesteps) > 0, sample)
    return jnp.where(add, mean + sigma * variance_noise, mean), x0


DenoiseFn = Callable[[jax.Array, jax.Array], jax.Array]


def sample_loop(
    schedule: NoiseSchedule,
    denoise_fn: DenoiseFn,
    initial_sample: jax.Array,
    step_noise: jax.Array | None = None,
    *,
    num_inference_steps: int | None = None,
    sampler: str | None = None,
    eta: float | None = None,
    unroll: bool = False,
) -> jax.Array:
    """Runs the reverse process from `initial_sample` (x_T) with `lax.scan`; traceable inside one `jit`.
    `unroll` traces every step into straight-line code instead of a device loop (longer compile; at batch 1 on
    a GPU it lets the whole call run as one graph of kernels).

    `denoise_fn(x, t)` gets x shaped like `initial_sample` and `t` an int32 (batch,) vector (every sample at
    the same step) and returns the model output of the config's prediction type. It should close over the
    conditioning computed once outside the loop. `step_noise` (num_steps, *x.shape) holds the standard normal
    noise each stochastic step adds (DDPM, or DDIM with eta > 0); it is unused for deterministic DDIM.
    """
    config = schedule.config
    sampler = config.sampler if sampler is None else sampler
    eta = config.eta if eta is None else eta
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    timesteps = inference_timesteps(config, num_inference_steps)
    prev = previous_timesteps(config, timesteps, sampler)
    num_steps = len(timesteps)
    stochastic = sampler == "ddpm" or eta > 0
    if stochastic:
        expected = (num_steps,) + tuple(initial_sample.shape)
        if step_noise is None or tuple(step_noise.shape) != expected:
            got = None if step_noise is None else tuple(step_noise.shape)
            raise ValueError(f"this sampler adds noise every step: step_noise must have shape {expected}, got {got}")
    else:
        step_noise = jnp.zeros((num_steps,), initial_sample.dtype)  # placeholder scanned alongside, never read
    batch = initial_sample.shape[0]

    def body(x, inputs):
        t, t_prev, noise = inputs
        t_batch = jnp.broadcast_to(t, (batch,)).astype(jnp.int32)
        model_output = denoise_fn(x, t_batch).astype(x.dtype)
        if sampler == "ddim":
            x, _ = ddim_step(
                schedule, model_output, t, t_prev, x, eta=eta, variance_noise=noise if eta > 0 else None
            )
        else:
            x, _ = ddpm_step(schedule, model_output, t, t_prev, x, noise.astype(x.dtype))
        return x, None

    xs = (jnp.asarray(timesteps), jnp.asarray(prev), step_noise)
    x, _ = jax.lax.scan(body, initial_sample, xs, unroll=num_steps if unroll else 1)
    return x


def sample(
    schedule: NoiseSchedule,
    denoise_fn: DenoiseFn,
    shape: tuple[int, ...],
    rng: jax.Array,
    num_inference_steps: int | None = None,
    *,
    sampler: str | None = None,
    eta: float | None = None,
    dtype=jnp.float32,
) -> jax.Array:
    """Draws x_T ~ N(0, I) of `shape` (batch first) and runs `sample_loop`; the noise comes from `rng`."""
    init_rng, step_rng = jax.random.split(rng)
    initial = jax.random.normal(init_rng, shape, dtype)
    n = len(inference_timesteps(schedule.config, num_inference_steps))
    step_noise = jax.random.normal(step_rng, (n, *shape), dtype)
    return sample_loop(
        schedule, denoise_fn, initial, step_noise, num_inference_steps=num_inference_steps, sampler=sampler, eta=eta
    )


def sample_training_timesteps(schedule: NoiseSchedule, rng: jax.Array, batch_size: int) -> jax.Array:
    """t ~ U{0, ..., T-1} per sample, as the reference's training step draws them."""
    return jax.random.randint(rng, (batch_size,), 0, schedule.num_train_timesteps, dtype=jnp.int32)
