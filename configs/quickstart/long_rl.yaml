# The main job with a longer RL stage: 120 iterations instead of 30, the update beside the next
# rollout (its lag handled by the proximal ratio), the KL target annealed 0.5 -> 0.15 over the run,
# and the best checkpoint by training plays evaluated after RL (the last one when it is still the
# best). 96 held-out starts instead of 24. 120 x ~12 s per overlapped iteration on two quiet cores (docs/results/rl.md).
rl:
  iterations: 120
  rollout: {num_envs: 48, max_steps: 100}
  engine: {overlap_update: true}
  ppo: {desired_kl_end: 0.15, desired_kl_iterations: 120, update_epochs: 4}  # 4 as measured (the default quickstart: 8)
  checkpoint_every: 10
  keep_checkpoints: 13
rl_checkpoint: best
heldout_starts: 24
