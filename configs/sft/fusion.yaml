# Same as default.yaml with Spatial Token Fusion: the frozen spatial encoder's grid tokens are
# fused into the visual tokens and its global tokens appended to the prefix.
policy:
  vision: efficientnet
  fusion: on
  spatial_checkpoint: runs/spatial/default/checkpoint   # written by `savla train spatial --config configs/spatial/default.yaml`
steps: 8000
batch_size: 64
lr: 3.0e-4
warmup_steps: 300
val_every: 1000
ckpt_every: 1000
eval_every: 0
final_eval_episodes: 10   # per task
