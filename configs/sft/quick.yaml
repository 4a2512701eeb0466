# A few minutes on two CPU cores: frozen EfficientNet features are cached, so a step only runs
# the projections, the prefix transformer and the action expert.
policy:
  vision: efficientnet
  fusion: off
steps: 1500
batch_size: 32
warmup_steps: 100
val_every: 500
ckpt_every: 500
eval_every: 0
final_eval_episodes: 3   # per task; enough to see that the policy does something
