# SFT on scripted-expert LIBERO-spatial demos (python -m savla.data.libero_demos ... --image-size 64
# --fast-render), fusion off. Success is measured afterwards with `savla eval --suite libero_spatial`
# in the LIBERO environment (fast_render=true, as the demos were rendered).
policy:
  vision: efficientnet
  fusion: off
steps: 5000
batch_size: 64
step_threads: 2       # each step's batch split over 2 threads (1.7-1.9x the steps/s of 1 on 2 quiet cores, docs/results/performance.md)
lr: 5.0e-4
ema_decay: 0.995
warmup_steps: 200
val_every: 500
ckpt_every: 500
final_eval_episodes: 0   # the tabletop evaluator does not apply; see the comment above
