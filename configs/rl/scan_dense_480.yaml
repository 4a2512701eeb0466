# SA-VLA RL at the length that works: scan_dense.yaml (SCAN on the last denoising step, dense phase
# reward, per-dimension ratio, KL-adaptive step) run for 480 iterations of 48 envs x 100 steps, each
# update beside the next rollout (its lag handled by the proximal ratio) and the KL target annealed
# 0.5 -> 0.15 over the first 120 iterations. From the shipped SFT policy (31.9% on its 48 unperturbed
# training starts) three seeds reached 91.0 / 97.2 / 94.4% there and +40 to +50 points on held-out
# starts (docs/results/rl.md; the same run as configs/quickstart/rl_480.yaml). About 2.25M env steps,
# 54 min of the 2-core machine's CPU per seed. Pick the training starts with rollout.tasks /
# rollout.perturb / rollout.train_subset (the default: 3 starts per task and cell of none, camera:3,
# robot_init:3, layout:3).
noise:
  mode: scan
  scan_alpha0: 0.2   # floor scale at iteration 0 ...
  scan_alpha1: 0.0   # ... decays linearly to this
  scan_steps: 80     # ... over this many iterations
  scan_beta: 100.0   # softplus adds <= 0.007 above max(floor, learned): the learned std is the std
  std_min: 0.04      # learned part in [0.04, 0.2]; starts at their geometric mean, 0.09
  std_max: 0.2
reward:
  kind: dense
rollout:
  stochastic_steps: last
  num_envs: 48
  max_steps: 100
ppo:
  ratio_level: dim          # one clipped ratio per Gaussian dimension
  lr_policy: 1.0e-5          # the starting step; adaptive_kl then scales it (x0.01 .. x10) to the KL band
  lr_schedule: adaptive_kl  # a fixed lr that suited one SFT policy moved another by approx-KL 23 in one update
  desired_kl: 0.5           # per decision, at the start ...
  desired_kl_end: 0.15      # ... annealed linearly to this
  desired_kl_iterations: 120  # ... over these iterations
  update_epochs: 4
  num_minibatches: 4
  critic_warmup_iterations: 2
  ent_coef: 0.0
iterations: 480
checkpoint_every: 10
keep_checkpoints: 49
engine:
  overlap_update: true
