# Spatial-encoder pretraining, the preset whose checkpoint the policy loads
# (runs/spatial/default/checkpoint). About 55 min on one CPU thread at 64x64 (3-4 min of it rendering).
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
  train_samples: 6000 # each a fresh scene + camera pose; rendering takes about 3 min
  test_samples: 300   # other scenes and held-out azimuth bands
steps: 1300
batch_size: 16
lr: 1.0e-3
warmup_steps: 50
eval_every: 650
ckpt_every: 100
num_threads: 1        # the machine is shared; raise it on a free one
