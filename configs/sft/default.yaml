# The baseline policy (fusion off) used as the SFT starting point of RL.
policy:
  vision: efficientnet
  fusion: off
steps: 8000
batch_size: 64
lr: 3.0e-4
warmup_steps: 300
val_every: 1000
ckpt_every: 1000
eval_every: 0
final_eval_episodes: 10   # per task
