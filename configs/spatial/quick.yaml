# A few minutes on one CPU thread: same architecture as default.yaml, less data and fewer steps.
# Good for checking that the pipeline works end to end, not for a usable encoder.
encoder:
  image_size: 64
  patch: 8
  dim: 128
  depth: 4
  heads: 4
  num_registers: 4
data:
  train_samples: 400
  test_samples: 100
steps: 150
batch_size: 16
warmup_steps: 15
eval_every: 0
ckpt_every: 50
num_threads: 1
