# "RL where success exists" at full length: the long_rl recipe (update beside the next rollout, KL
# target 0.5 -> 0.15 over the first 120 iterations, best checkpoint by training plays) run for 480
# iterations from the shipped SFT policy (31.9% on its 48 training starts). Three seeds reached
# 91.0 / 97.2 / 94.4% on the training starts (last checkpoint; 91.0 / 94.4 / 91.0% at the best one)
# and +40 to +50 points on 96 held-out starts: docs/results/rl.md. About 2.25M env steps and
# 54 min of the 2-core machine's CPU per seed (6,500 CPU seconds).
rl:
  iterations: 480
  rollout: {num_envs: 48, max_steps: 100}
  engine: {overlap_update: true}
  ppo: {desired_kl_end: 0.15, desired_kl_iterations: 120, update_epochs: 4}  # 4 as measured (the default quickstart: 8)
  checkpoint_every: 10
  keep_checkpoints: 49
rl_checkpoint: best
heldout_starts: 24
