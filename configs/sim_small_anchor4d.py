"""AnchorVLA4D at a trainable size in the simulator: one of the three variants of issue 19's comparison (the paper's
Table 3 in simulation), which share everything but `model.variant` (sim_small_anchor.py, sim_small_vanilla.py).

Command:   python train.py --config configs/sim_small_anchor4d.py
Hardware:  one GPU (H100 or H200); the collection runs on the host's CPU cores (MuJoCo's C engine).
Run time:  not yet measured (written 2026-12-24; the GPU could not be had for it). Sized to train and be evaluated
           within about ten minutes on one H100, compiles included: 64 scripted-expert episodes per task on random
           layouts that never coincide with the canonical ones (shared by the three variants through one
           sim_demos directory), 6000 steps at batch 64 of a 112 x 112 model with the tiny Qwen2.5-VL preset, a
           4-block spatial encoder trained from scratch (no Any4D weights can be had here) and a ScaleDP-S head,
           then all 24 canonical episodes of each task x 3 seeds closed-loop (288 episodes).
Expected outcome: not known yet. The issue's goal is >= 70% average success for the best of the three; the tiny
           embedded default (56 x 56, 32 demonstrations, 4000 steps at batch 16) reaches 0/96 (docs/results.md),
           limited by fitting and by 8 layouts per task, which this size and data are meant to lift.
"""

from anchorvla_jax.training.config import base_config



def get_config():
    c = base_config()
    m = c.model
    m.variant = "anchor4d"
    m.dtype = "bfloat16"
    m.attention_impl = "auto"
    m.image_size = 112  # 8 x 8 patches per image: 16 decoder tokens
    m.prompt_length = 0  # derived from the instructions and the template
    m.vlm.update(preset="tiny", scan=False, remat="none")
    # Trained, not frozen: there are no pretrained Any4D weights to freeze (docs/deviations.md).
    m.spatial_encoder.update(dim=128, depth=4, num_heads=4, intermediate_layers=(1, 2), trainable="all", scan=False,
                             remat="none")
    m.fusion.update(hidden_dim=256, combine_out_dim=256)
    m.head.update(size="S", depth=6)
    m.diffusion.prediction_type = "sample"  # x0, as the embedded default (issue 19's ladder)

    c.data.datasets = []
    c.data.sim_demos.update(enabled=True, out_dir="runs/sim_small/sim_demos", tasks="all", episodes_per_task=64,
                            image_size=128, backend="mujoco")
    c.data.num_threads = 8

    c.optimizer.update(learning_rate=3e-4, schedule="cosine", warmup_fraction=0.05, weight_decay=0.0)

    c.train.update(workdir="runs/sim_small_anchor4d", total_steps=6000, global_batch_size=64, log_every=50,
                   checkpoint_every=2000, seed=0)
    c.train.update(eval_episodes=24, eval_seeds="0,1,2", eval_execute_steps=1)
    return c
