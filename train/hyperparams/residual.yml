# Recipe of the shipped model `residual` (policies/weights/residual.zip; README, "Policies"): SAC's
# actor cloned from the rule slack_and_arm_offsets (policies/demonstrations.py), on the whole task
# (dilation and insertion), driving both arms' world x, y and z (alpha 0.15 each), with both arms'
# calibration errors from the camera tool tracker observed (observe_tool_offset, observe_jaw_offset;
# tool_tracking: network), on the rim-frame controller corrected by the tracked shunt placement
# (scripted_config tracked), trained on hand-offs (shunt_grasp: handoff); dilation + screw only (act_in):
#   avsi-train residual --env AVSI/ShuntInsertionResidual-v0 --algo sac --n-envs 2 --seed 0 --timesteps 80000 \
#       --hyperparams train/hyperparams/residual.yml --out runs/residual
#   cp runs/residual/checkpoints/model_40000_steps.zip policies/weights/residual.zip
#   cp runs/residual/best_model.json policies/weights/residual.json
# The shipped file is the 40,000-step checkpoint: the clone after the critic's warm-up, before any
# SAC update (the run was stopped by SIGTERM after that evaluation). It was made as runs/residual_handoff
# from this file, then named residual_handoff.yml, and shipped by the rule written before it was trained
# (docs/table1/DECIDED_BEFORE_residual_handoff.txt; docs/tool_tracking.md, "The shipped residual").
# The model before it, the same recipe without the tracked controller and the hand-offs, is in git
# history (commit ac7e00f).

AVSI/ShuntInsertionResidual-v0:
  n_timesteps: !!float 8e4
  policy: MlpPolicy
  n_envs: 2
  env_kwargs:
    scripted_config: {frame: rim, tracked: true}  # the rim-frame controller, corrected by the tracked shunt placement
    perception: unet
    randomize: true
    grid_fraction: 0.5
    noise: true
    tool_tracking: network  # both arms' calibration errors and the shunt's placement from the camera tool tracker
    shunt_grasp: handoff  # the shunt placed in PSM2's jaw as a hand-off leaves it (Table I's robot preset)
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
