# SDE exploration + sparse reward. Diff over the defaults in savla.rl.config.RLConfig
# (`savla train rl --config configs/rl/sde_sparse.yaml --init SFT_DIR`).
noise:
  mode: sde        # fixed std sqrt(dt) * a * sqrt(t / (1 - t)), mean corrected to keep the marginals
  sde_a: 0.5
reward:
  kind: sparse     # +1 on the first successful step
