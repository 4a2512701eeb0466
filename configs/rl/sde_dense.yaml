# SDE exploration + phase-based dense reward (Reach -> Place -> Leave).
noise:
  mode: sde
  sde_a: 0.5
reward:
  kind: dense
