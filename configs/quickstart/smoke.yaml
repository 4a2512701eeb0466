# Seconds-scale wiring check of the whole main job from scratch (used by the tests): every stage
# runs, none learns anything useful. The real main job is `savla quickstart` with its defaults.
sft_policy: ""
tasks: [left-cube-plate]
demo_episodes: 4
spatial: {steps: 2, data: {train_samples: 8, test_samples: 4}, batch_size: 4, ckpt_every: 1}
distill: {steps: 2, batch_size: 4, val_frames: 8, num_threads: 1}
sft: {steps: 4, batch_size: 4, warmup_steps: 1, val_every: 0, ckpt_every: 2, final_eval_episodes: 0}
rl: {iterations: 1, rollout: {num_envs: 2, chunks_per_iter: 2, max_steps: 10}}
train_starts: 1
plays: 2
heldout_starts: 1
eval_num_envs: 1
eval_max_steps: 10
videos: 1
eval_workers: 1  # evaluations of 1-2 short episodes: starting processes for them costs more than it saves (tests/experiments/test_cache.py plays them side by side)
