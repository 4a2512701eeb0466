# RL where success exists: from an SFT policy that solves some unperturbed starts, SA-VLA RL (fused
# policy, SCAN, dense reward) on pinned unperturbed starts. Success on those starts (few-shot, 3 plays
# each) and on held-out unperturbed starts (zero-shot), before and after RL, paired per episode.
title: "RL sanity: SA-VLA RL where the SFT policy already succeeds sometimes"
description: >
  SA-VLA RL (fused policy, SCAN exploration on the last denoising step, dense phase reward) from an
  under-trained fused SFT policy, on 12 pinned unperturbed starts per task. Few-shot: the training
  starts, 3 plays each; zero-shot: disjoint unperturbed starts of the same tasks.
table_families: [none]
arms:
  - {name: "SA-VLA (SCAN + dense + fusion)", policy: fused, rl_preset: configs/rl/scan_dense.yaml}
scales:
  smoke:   # end to end (demos, spatial encoder, SFT, RL, evaluation) in a few minutes: the wiring, not results
    seeds: [0]
    tasks: [left-cube-plate]
    demo_episodes: 4
    spatial_preset: configs/spatial/quick.yaml
    spatial: {steps: 2, data: {train_samples: 8, test_samples: 4}, batch_size: 4, ckpt_every: 1}
    sft: {steps: 4, batch_size: 4, warmup_steps: 1, val_every: 0, ckpt_every: 2, final_eval_episodes: 0}
    rl:
      iterations: 2
      rollout: {num_envs: 2, chunks_per_iter: 2, max_steps: 10, train_subset: 1, perturb: [none]}
      ppo: {update_epochs: 1, num_minibatches: 2, critic_warmup_iterations: 0}
    curve_every: 2
    few_shot_eval: true
    eval: {perturb: "none", curve_perturb: "none", samples_per_cell: 2, epochs: 1, num_envs: 1, max_steps: 10, videos: 1, few_shot_repeats: 2}
  quick:
    seeds: [0]
    tasks: [left-cube-plate, right-cube-tray, between-cube-plate, can-left-plate]
    demo_episodes: 120
    spatial_preset: configs/spatial/quick.yaml
    sft: {steps: 1500, batch_size: 32, warmup_steps: 100, val_every: 0, ckpt_every: 500, final_eval_episodes: 0}
    rl:
      iterations: 20
      rollout: {num_envs: 48, max_steps: 100, perturb: [none], train_subset: 12}
      noise: {scan_steps: 20}
    curve_every: 10
    few_shot_eval: true
    eval: {perturb: "none", curve_perturb: "none", samples_per_cell: 12, epochs: 1, num_envs: 8, max_steps: 100, videos: 1, few_shot_repeats: 3}
  # goal A at full length: the quickstart's long recipe (configs/quickstart/rl_480.yaml: 480 overlapped
  # iterations, KL target 0.5 -> 0.15 over the first 120) on the quickstart's 48 pinned starts, with its
  # evaluation sizes (3 plays of each training start, 24 held-out starts per task). Trains its own
  # under-trained fused SFT policy as `savla quickstart --from-scratch` does (a third of a 3000-step
  # schedule); `fused_sft_checkpoint=assets/quickstart/policy` starts from the shipped policy instead
  # (the runs of docs/results/rl.md). About 6,500 CPU seconds of RL per seed (54 min of the two cores).
  long:
    seeds: [0]
    tasks: [left-cube-plate, right-cube-tray, between-cube-plate, can-left-plate]
    demo_episodes: 240
    spatial_preset: configs/spatial/quick.yaml
    sft: {steps: 3000, stop_after: 1000, warmup_steps: 200, val_every: 500, ckpt_every: 500, final_eval_episodes: 0}
    rl:
      iterations: 480
      checkpoint_every: 10
      keep_checkpoints: 49
      rollout: {num_envs: 48, max_steps: 100, perturb: [none], train_subset: 12}
      engine: {overlap_update: true}
      ppo: {desired_kl_end: 0.15, desired_kl_iterations: 120}
    curve_every: 0
    few_shot_eval: true
    eval: {perturb: "none", samples_per_cell: 24, epochs: 1, num_envs: 4, max_steps: 100, videos: 2, few_shot_repeats: 3}
  full:
    seeds: [0, 1, 2]
    tasks: []
    demo_episodes: 600
    spatial_preset: configs/spatial/default.yaml
    sft: {steps: 1500}
    rl: {iterations: 100, rollout: {num_envs: 64, max_steps: 240, perturb: [none], train_subset: 8}}
    curve_every: 10
    few_shot_eval: true
    eval: {perturb: "none", curve_perturb: "none", samples_per_cell: 8, epochs: 1, num_envs: 16, max_steps: 240, videos: 4, few_shot_repeats: 3}
