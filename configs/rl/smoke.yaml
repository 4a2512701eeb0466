# Tiny run for tests and a quick check that everything is wired (seconds on a laptop CPU).
iterations: 2
checkpoint_every: 1
tensorboard: false
noise:
  mode: scan
  scan_steps: 2
reward:
  kind: dense
rollout:
  num_envs: 2
  chunks_per_iter: 2
  train_subset: 1
  perturb: [none]
ppo:
  update_epochs: 1
  num_minibatches: 2
value:
  hidden: 32
  layers: 1
