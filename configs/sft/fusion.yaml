# Same as default.yaml with Spatial Token Fusion: the frozen spatial encoder's grid tokens are
# fused into the visual tokens and its global tokens appended to the prefix.
policy:
  vision: efficientnet
  fusion: on
  spatial_checkpoint: runs/spatial/default/checkpoint   # written by `savla train spatial --config configs/spatial/default.yaml`
steps: 1800           # ~6 epochs of 600 demos (20k frames); ~45 min on a shared 2-core CPU
batch_size: 64
step_threads: 2       # each step's batch split over 2 threads (1.7-1.9x the steps/s of 1 on 2 quiet cores, docs/results/performance.md)
lr: 5.0e-4
ema_decay: 0.995      # short run: average over the last ~200 steps, not 1000
warmup_steps: 300
val_every: 600
ckpt_every: 600
eval_every: 0
final_eval_episodes: 10   # per task
