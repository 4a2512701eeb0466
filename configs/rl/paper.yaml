# The method's published RL settings (SA-VLA on LIBERO with pi0.5), kept for reproduction: SCAN floor
# 0.2 -> 0 over 80 iterations with the softplus sharpness of the reference code, dense phase reward
# (lambda 0.3, each step clipped at 0.1), 64 envs x 240-step episodes, one epoch, lr 5e-6 with minibatches
# of about 1024 decisions (64 envs x 48 chunks / 3), PPO clip 0.2, gamma 0.99, GAE lambda 0.95.
iterations: 100
noise:
  mode: scan
  scan_alpha0: 0.2
  scan_alpha1: 0.0
  scan_steps: 80
  scan_beta: 10.0
reward:
  kind: dense
  dense: {lambda_: 0.3, clip: 0.1}
rollout:
  num_envs: 64
  max_steps: 240
ppo:
  lr_policy: 5.0e-6
  update_epochs: 1
  num_minibatches: 3
  clip_coef: 0.2
  gamma: 0.99
  gae_lambda: 0.95
  max_grad_norm: 1.0
