# A depth-2 copy of a fused policy's depth-4 spatial encoder, trained to give the same output tokens
# on the frames of the policy's own demos, then swapped into the policy (OUT/policy):
#   savla train spatial-distill --config configs/spatial_distill/default.yaml checkpoint=DIR demos=FILE.hdf5
# 3.5-4.5 minutes on two CPU cores for the quickstart's 240 demos (7.6k frames; docs/results/performance.md).
depth: 2
steps: 400
batch_size: 32
lr: 3.0e-4
warmup_steps: 20
val_frames: 512
num_threads: 2
