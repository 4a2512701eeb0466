# Spatial-encoder pretraining, the preset whose checkpoint the policy loads
# (runs/spatial/default/checkpoint). 8000 steps: about 47 min of one CPU thread at 64x64 on the AVX512-BF16
# kind (2,793 CPU seconds, 3 min of them rendering; docs/results/spatial_encoder.md); on the AVX2 kind's two
# cores at step_threads 2, about 63-69 min of steps (measured per step, not as a whole run).
# Unlisted keys keep the defaults of SpatialPretrainConfig (src/savla/train/spatial.py).
encoder:
  image_size: 64
  patch: 8            # 8x8 grid of patch tokens per view
  dim: 128
  depth: 4            # 4 frame + 4 global blocks (~1.6M params)
  heads: 4
  num_registers: 4
heads:
  pose_head: world    # each camera's world pose from its camera token + patch grid, composed to relative
data:
  train_samples: 10000 # each a fresh scene + camera pose; rendering all splits takes about 5 min
  test_samples: 300    # other scenes and held-out azimuth bands
  azimuth_deg: 105     # +-105 deg, past the +-75 of the camera perturbations; the held-out bands
                       # [-60, -45), [0, 15), [60, 75) then lie inside the trained range
steps: 8000         # 2800 until 2026-12-24: every test metric still fell there; by 8000 they flatten
batch_size: 16
lr: 1.0e-3
warmup_steps: 50
eval_every: 700
ckpt_every: 100
num_threads: 1        # one intra-op thread per step thread
step_threads: 2       # each step's batch split over 2 threads: 474-517 ms per step on 2 quiet AVX2 cores against
                      # 829-900 at one thread and 511-598 at num_threads=2 (docs/results/performance.md)
