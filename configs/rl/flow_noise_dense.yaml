# Learned, bounded exploration noise + phase-based dense reward.
noise:
  mode: flow_noise
reward:
  kind: dense
ppo:
  ent_coef: 0.001
