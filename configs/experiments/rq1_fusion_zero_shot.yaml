# RQ1: does Spatial Token Fusion make the SFT policy more robust, zero-shot, to view and
# initial-state shifts? Two SFT policies that differ only in `policy.fusion`, no RL.
# `savla experiment rq1_fusion_zero_shot --scale quick|full|long [sft_checkpoint=DIR fused_sft_checkpoint=DIR]`
title: "RQ1: Spatial Token Fusion, zero-shot (SFT only)"
description: >
  SFT without and with spatial token fusion, evaluated zero-shot on camera-viewpoint (View) and
  robot initial-state (Init State) perturbations, levels 1-5. The method reports fusion helping
  view shifts more than init-state shifts (its Table 1).
table_families: [camera, robot_init]
arms:
  - {name: "SFT (no fusion)", policy: plain}
  - {name: "SFT + fusion", policy: fused}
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
      rollout: {num_envs: 2, chunks_per_iter: 2, max_steps: 10, train_subset: 1, perturb: ["camera:3"]}
      ppo: {update_epochs: 1, num_minibatches: 2, critic_warmup_iterations: 0}
    eval: {perturb: "camera:1", curve_perturb: "camera:1", samples_per_cell: 2, epochs: 1, num_envs: 1, max_steps: 10, videos: 1, few_shot_repeats: 2}
  quick:
    seeds: [0, 1]
    tasks: [left-cube-plate, right-cube-tray, between-cube-plate, can-left-plate]
    demo_episodes: 120
    spatial_preset: configs/spatial/quick.yaml
    sft: {steps: 800, batch_size: 32, warmup_steps: 100, val_every: 0, ckpt_every: 400, final_eval_episodes: 0}
    eval: {perturb: "camera:1-5,robot_init:1-5", samples_per_cell: 2, epochs: 1, num_envs: 2, max_steps: 80, videos: 2}
  # Table 1 with training seeds: each seed trains its own plain and fused SFT policy (sft_per_seed) on the
  # same 480 demos of the quick tasks, to convergence (5000 steps, the scan_few_shot long scale's SFT, so
  # its seed-0 fused policy is that stage), and both play the same 240 zero-shot episodes per seed
  # (6 samples per task and camera / robot_init level). The report pairs fusion against no fusion.
  # Pass the encoder to fuse: spatial_checkpoint=runs/spatial/default/checkpoint (configs/spatial/default.yaml).
  long:
    seeds: [0, 1, 2]
    sft_per_seed: true
    tasks: [left-cube-plate, right-cube-tray, between-cube-plate, can-left-plate]
    demo_episodes: 480
    spatial_preset: configs/spatial/default.yaml
    sft: {steps: 5000, warmup_steps: 200, ema_decay: 0.995, val_every: 1000, ckpt_every: 500, final_eval_episodes: 10}
    eval: {perturb: "camera:1-5,robot_init:1-5", samples_per_cell: 6, epochs: 1, num_envs: 4, max_steps: 100, videos: 2}
  full:
    seeds: [0, 1]
    tasks: []                 # all 12 tasks
    demo_episodes: 600
    spatial_preset: configs/spatial/default.yaml
    # the presets as they are (1800 steps)
    eval: {perturb: "camera:1-5,robot_init:1-5", samples_per_cell: 1, epochs: 5, num_envs: 80, max_steps: 240, videos: 4}
