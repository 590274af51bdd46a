# Recipe of the shipped model `residual` (policies/weights/residual.zip; README, "Residual RL"):
# SAC's actor cloned from the rule slack_and_arm_offsets (policies/demonstrations.py), on the whole
# task (dilation and insertion), driving both arms' world x, y and z (alpha 0.15 each), with both
# arms' calibration errors as the camera measures them observed (observe_tool_offset: PSM2's at
# reset; observe_jaw_offset: PSM1's, by its jaw at the start); dilation + screw episodes only (act_in):
#   avsi-train residual --env AVSI/ShuntInsertionResidual-v0 --algo sac --n-envs 2 --seed 0 --timesteps 80000 \
#       --hyperparams train/hyperparams/residual.yml --out runs/residual
#   cp runs/residual/checkpoints/model_40000_steps.zip policies/weights/residual.zip
#   cp runs/residual/best_model.json policies/weights/residual.json
# The shipped file is the 40,000-step checkpoint: the clone after the critic's warm-up, before any
# SAC update (the run was stopped by SIGTERM after that evaluation). It was made as experiment
# sac_arm_offsets_demo (record: docs/history/residual/experiments/sac_arm_offsets_demo/), with the file
# then named residual_arm_sac.zip; its metadata (residual.json) holds this file's env_kwargs.
# Why: PSM1's calibration error moves its grasp off the point the camera chose; with it set to 0 the
# previous model had 96 of 100 dev trials at 0 deg / 14 mm against 92, and the same taken out only
# once the insertion starts had 91 (policies.demonstrations.SlackAndArmOffsets).

AVSI/ShuntInsertionResidual-v0:
  n_timesteps: !!float 8e4
  policy: MlpPolicy
  n_envs: 2
  env_kwargs:
    scripted_config: {frame: rim}  # trained on the rim-frame controller (scripted-rim), as every model before the paper's controller
    perception: unet
    randomize: true
    grid_fraction: 0.5
    noise: true
    tool_tracking: network  # both arms' calibration errors from the camera tool tracker (avsi_gym.envs.tool_tracking)
    reward_weights: {progress: 0.0, strain: 0.0, time: 0.0}  # success 10, slip 5
    alpha: [0.15, 0.15, 0.15, 0, 0, 0, 0, 0.15, 0.15, 0.15, 0, 0, 0, 0]  # PSM1 and PSM2 x, y, z (3.75 mm/s each)
    compact_action: true
    accumulate: true
    observe_forces: true
    deadband: 0.5  # clone outputs under 0.5 are exactly 0 (policies.residual.apply_deadband)
    observe_plan: true  # the controller's plan (dilate, screw), as the rule reads it
    observe_tool_offset: true  # PSM2's calibration error, measured at reset (avsi_gym.perception.tool)
    observe_jaw_offset: true  # PSM1's, measured by its jaw in the camera's frame at the start
    act_in: [dilation_screw]  # the experiment it acts in; every training episode is one (no ablations)
  learning_rate: !!float 3e-4
  buffer_size: 200000
  batch_size: 256
  learning_starts: 40000  # about 100 whole-task episodes, about half of them the demonstration's
  gamma: 0.995
  tau: 0.005
  train_freq: 64
  gradient_steps: 64
  use_sde: true
  ent_coef: 0.001
  policy_kwargs: "dict(net_arch=[256, 256], log_std_init=-2)"
  callback: train.residual.ZeroResidualInit

avsi-train:
  AVSI/ShuntInsertionResidual-v0:
    demo_policy: slack_and_arm_offsets
    demo_fraction: 0.5
    bc_steps: 12000
    critic_warmup_steps: 2000
    eval_freq: 40000
    eval_episodes: 30
    checkpoint_freq: 40000
