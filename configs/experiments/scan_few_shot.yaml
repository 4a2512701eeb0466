# SA-VLA's RL step alone: SCAN exploration + dense reward from an SFT policy, trained on the few-shot
# perturbed subset (3 samples per task x perturbation cell). Every `curve_every` iterations the
# checkpoint is evaluated on that training subset (few-shot) and on held-out samples (zero-shot).
title: "SCAN + dense reward: few-shot RL from the SFT policy"
description: >
  PPO over the denoising chain with SCAN exploration and the Reach -> Place -> Leave dense reward,
  starting from the SFT policy, on the few-shot training subset (3 samples per task x cell of
  none, camera:3, robot_init:3, layout:3). Success on that subset vs RL iteration, and zero-shot
  on disjoint samples.
table_families: [camera, robot_init]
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
      rollout: {num_envs: 2, chunks_per_iter: 2, max_steps: 10, train_subset: 1, perturb: ["camera:3"]}
      ppo: {update_epochs: 1, num_minibatches: 2, critic_warmup_iterations: 0}
    curve_every: 2
    few_shot_eval: true
    eval: {perturb: "camera:1", curve_perturb: "camera:1", samples_per_cell: 2, epochs: 1, num_envs: 1, max_steps: 10, videos: 1, few_shot_repeats: 2}
  # cells the SFT policy never solves give on-policy RL nothing to reinforce; to clone the scripted
  # expert's demos of such cells beside PPO (rl.demo_loss), add for instance
  #   run.rl.demo_loss.coef=0.1 "run.rl_demo_perturb=[robot_init:3]" run.rl_demo_episodes=60
  quick:
    seeds: [0]
    tasks: [left-cube-plate, right-cube-tray, between-cube-plate, can-left-plate]
    demo_episodes: 120
    spatial_preset: configs/spatial/quick.yaml
    sft: {steps: 800, batch_size: 32, warmup_steps: 100, val_every: 0, ckpt_every: 400, final_eval_episodes: 0}
    # 48 envs, 3 per training cell (each draws one of its cell's 3 starts per episode); the preset's
    # noise (SCAN on the last denoising step), ratio (per dimension), lr and epochs; SCAN's floor over K = 80.
    rl:
      iterations: 80
      checkpoint_every: 10
      keep_checkpoints: 10
      rollout: {num_envs: 48, max_steps: 100}
      noise: {scan_steps: 80}
    curve_every: 10
    few_shot_eval: true
    # every checkpoint plays each of the 48 training starts 3 times (its own flow noise each time)
    eval: {perturb: "camera:1-5,robot_init:1-5", curve_perturb: "camera:3,robot_init:3", samples_per_cell: 1, epochs: 1, num_envs: 2, max_steps: 100, videos: 1, few_shot_repeats: 3}
  # goal B of "RL that works": the 480-iteration recipe that lifted the unperturbed training starts to
  # >= 91% (configs/quickstart/rl_480.yaml), here on the perturbed few-shot subset, from a fused SFT
  # policy trained to convergence on 480 demos (the "matched" policy, not an under-trained one). The
  # robot_init:3 starts, which the SFT policy never solves (so on-policy RL has nothing to reinforce
  # there), grow from a quarter of their offset to the whole over the first 240 iterations
  # (rollout.curriculum). The scripted expert's demos of that cell cloned beside PPO instead:
  #   run.rl.rollout.curriculum.families=[] run.rl.demo_loss.coef=0.1 "run.rl_demo_perturb=[robot_init:3]" run.rl_demo_episodes=60
  # or, with no sample from outside the few-shot subset, the expert from the cell's own training starts at the
  # curriculum's fractions (one demo each):
  #   run.rl.demo_loss.coef=0.5 "run.rl_demo_perturb=[robot_init:3]" run.rl_demo_from=training_starts "run.rl_demo_fractions=[0.25, 0.5, 0.75, 1.0]"
  # A curriculum per start that also steps back down (held where each start still succeeds sometimes):
  #   run.rl.rollout.curriculum.mode=per_start run.rl.rollout.curriculum.gate=0.75 run.rl.rollout.curriculum.window=4 run.rl.rollout.curriculum.down_gate=0.25
  # Corrective SFT demos (the expert's held pushes on the first 6 steps of half the episodes, pushed steps left
  # out) with the shipped depth-2 encoder met goal B in seed 0 (every training cell >= 80%, robot_init:3 86%,
  # zero-shot +20.8; docs/results/rl.md, 2026-12-25 evening):
  #   spatial_checkpoint=assets/quickstart/policy/spatial run.demo_noise.std=0.5 run.demo_noise.hold=3
  #   run.demo_noise.steps=6 run.demo_noise.fraction=0.5 run.demo_noise.drop_pushed=true
  # One seed per command (run.seeds=[N]) so seeds can run side by side once the SFT stage is cached.
  # Zero-shot: 6 held-out samples per task and camera / robot_init level (240 episodes per arm).
  long:
    seeds: [0]
    tasks: [left-cube-plate, right-cube-tray, between-cube-plate, can-left-plate]
    demo_episodes: 480
    spatial_preset: configs/spatial/default.yaml
    sft: {steps: 5000, warmup_steps: 200, ema_decay: 0.995, val_every: 1000, ckpt_every: 500, final_eval_episodes: 10}
    rl:
      iterations: 480
      checkpoint_every: 10
      keep_checkpoints: 49
      rollout: {num_envs: 48, max_steps: 100, curriculum: {families: [robot_init], start: 0.25, iterations: 240}}
      engine: {overlap_update: true}
      ppo: {desired_kl_end: 0.15, desired_kl_iterations: 120}
    curve_every: 0
    few_shot_eval: true
    eval: {perturb: "camera:1-5,robot_init:1-5", samples_per_cell: 6, epochs: 1, num_envs: 4, max_steps: 100, videos: 2, few_shot_repeats: 3}
  full:
    seeds: [0, 1]
    tasks: []
    demo_episodes: 600
    spatial_preset: configs/spatial/default.yaml
    rl: {iterations: 100, rollout: {num_envs: 64, max_steps: 240}}
    curve_every: 10
    few_shot_eval: true
    eval: {perturb: "camera:1-5,robot_init:1-5", curve_perturb: "camera:3,robot_init:3,layout:3", samples_per_cell: 1, epochs: 5, num_envs: 80, max_steps: 240, videos: 4, few_shot_repeats: 3}
