# The baseline policy (fusion off) used as the SFT starting point of RL.
policy:
  vision: efficientnet
  fusion: off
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
