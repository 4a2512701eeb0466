# Learned, bounded exploration noise (std in [0.08, 0.16]) + sparse reward.
noise:
  mode: flow_noise
reward:
  kind: sparse
ppo:
  ent_coef: 0.001  # a small entropy bonus keeps the learned std from collapsing early
