"""The embedded default: a tiny AnchorVLA4D trained on simulated demonstrations, on any machine.

Command:   python train.py --config configs/sim_tiny.py
Hardware:  two CPU cores are enough (no GPU, no downloads).
Run time:  about 5-7 minutes on two shared cores from a clean clone (291 s measured 2026-12-24, load 2.0-2.6):
           collecting 8 scripted-expert episodes per task on random layouts that never coincide with the canonical
           evaluation layouts (MuJoCo's C engine on a CPU host, ~30 s; cached in runs/sim_tiny/sim_demos), converting
           them to a frame store, compiling, 4000 training steps at batch 16 (~16 steps/s), then the final checkpoint
           closed-loop on all 24 canonical episodes of each task, seed 0 (96 episodes, 35-80 s).
Outcome:   checkpoints in runs/sim_tiny/checkpoints (every 1000 steps), metrics in runs/sim_tiny/metrics.jsonl and
           TensorBoard files, the success table printed at the end and written (per-task successes and n, Wilson
           95% intervals) into runs/sim_tiny/summary.json ("evaluation"), every episode in eval_results.json. The
           x0 loss falls about 0.8 -> 0.06-0.1. Measured success: 0/96 (1 grasp): the tiny model does not fit 32
           noisy demonstrations of random layouts in these steps, let alone generalise to the canonical ones (an
           overfit on one layout does solve it: docs/results.md has the ladder, open-loop errors and overfit runs).
           Re-running the command resumes from the latest checkpoint and evaluates again.
"""

from anchorvla_jax.training.config import base_config


def get_config():
    c = base_config()
    m = c.model
    m.variant = "anchor4d"
    m.dtype = "float32"
    m.attention_impl = "xla"
    m.image_size = 56  # 4x4 patches per image: 4 decoder tokens
    m.prompt_length = 160  # the built-in byte tokenizer spells the system prompt byte by byte
    m.vlm.update(preset="tiny", scan=False, remat="none")
    m.spatial_encoder.update(dim=32, depth=4, num_heads=2, intermediate_layers=(1, 2), scan=False, remat="none")
    m.fusion.update(hidden_dim=64, combine_out_dim=64)
    m.head.update(size="Ti", depth=2, width=64, num_heads=2)
    # The head predicts the clean chunk (x0) instead of the noise: with 10 diffusion steps an epsilon loss is nearly
    # met from the noisy input alone at the high-noise steps, where sampling starts, so the conditioning trained
    # slowly (issue 19's overfit check: gripper agreement 0.65 -> 0.76 on the training frames, at equal steps).
    m.diffusion.prediction_type = "sample"

    c.data.datasets = []
    # Random layouts, never the canonical evaluation ones (sim.tasks.coincides_with_canonical); the commanded actions
    # as labels (sim_demos.action_labels, the base default).
    c.data.sim_demos.update(enabled=True, out_dir="runs/sim_tiny/sim_demos", tasks="all", episodes_per_task=8,
                            image_size=64)
    c.data.num_threads = 2

    c.optimizer.update(learning_rate=1e-3, schedule="cosine", warmup_fraction=0.05, weight_decay=0.0)

    c.train.update(workdir="runs/sim_tiny", total_steps=4000, global_batch_size=16, log_every=10,
                   checkpoint_every=1000, seed=0)
    # The run ends with the final checkpoint closed-loop on all 24 canonical episodes of each task (seed 0).
    c.train.update(eval_episodes=24, eval_seeds="0", eval_execute_steps=1)
    return c
