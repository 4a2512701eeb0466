# SA-VLA: SCAN exploration (learned std above a decaying SDE-shaped floor) + dense phase reward.
noise:
  mode: scan
  scan_alpha0: 0.2   # floor scale at iteration 0 ...
  scan_alpha1: 0.0   # ... decays linearly to this
  scan_steps: 80     # ... over this many iterations
  scan_beta: 10.0
reward:
  kind: dense
ppo:
  ent_coef: 0.001
