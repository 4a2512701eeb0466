# Fixed SDE noise vs learned flow noise, each under a sparse and a dense reward.
title: "Exploration noise: SDE vs learned (flow_noise)"
description: >
  RL from the fused SFT policy with SDE or learned (flow_noise) exploration noise, under sparse
  and dense rewards: rollout success vs RL iteration and final zero-shot success.
table_families: [camera, robot_init]
arms:
  - {name: "SDE + sparse", policy: fused, rl_preset: configs/rl/sde_sparse.yaml}
  - {name: "flow_noise + sparse", policy: fused, rl_preset: configs/rl/flow_noise_sparse.yaml}
  - {name: "SDE + dense", policy: fused, rl_preset: configs/rl/sde_dense.yaml}
  - {name: "flow_noise + dense", policy: fused, rl_preset: configs/rl/flow_noise_dense.yaml}
scales:
  quick:
    seeds: [0, 1]
    tasks: [left-cube-plate, right-cube-tray, between-cube-plate, can-left-plate]
    demo_episodes: 120
    spatial_preset: configs/spatial/quick.yaml
    sft_overrides: [steps=800, batch_size=32, warmup_steps=100, val_every=0, ckpt_every=400, final_eval_episodes=0]
    rl_overrides: [iterations=8, rollout.num_envs=4, rollout.max_steps=80, noise.scan_steps=8]
    eval: {perturb: "camera:1-5,robot_init:1-5", samples_per_cell: 1, epochs: 1, num_envs: 2, max_steps: 80, videos: 1}
  full:
    seeds: [0, 1]
    tasks: []
    demo_episodes: 600
    spatial_preset: configs/spatial/default.yaml
    sft_overrides: []
    rl_overrides: [iterations=100, rollout.num_envs=64, rollout.max_steps=240]
    eval: {perturb: "camera:1-5,robot_init:1-5", samples_per_cell: 1, epochs: 5, num_envs: 80, max_steps: 240, videos: 4}
