# PPO on the residual AVSI envs (avsi-train residual --algo ppo).
#
# RL Baselines3 Zoo's hyperparameter format: see sac.yml for how avsi-train and RL Zoo
# read it. PPO has no replay buffer, so no baseline warm-up; the zeroed action_net makes
# the policy's mean the baseline, and log_std_init keeps the first residuals small.

AVSI/InsertionResidual-v0: &insertion
  n_timesteps: !!float 2e5
  policy: MlpPolicy
  n_envs: 2
  env_kwargs:
    perception: oracle
    randomize: true
    noise: true
  n_steps: 1024          # per env
  batch_size: 128
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.995
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], vf=[256, 256]), log_std_init=-1.0)"
  callback: train.residual.ZeroResidualInit

AVSI/ShuntInsertionResidual-v0:
  <<: *insertion
  n_timesteps: !!float 3e5

AVSI/DilationResidual-v0:
  <<: *insertion
  n_timesteps: !!float 5e4
  n_steps: 512
  gamma: 0.99

avsi-train:
  AVSI/InsertionResidual-v0: &avsi
    eval_freq: 10000
    eval_episodes: 20
    checkpoint_freq: 20000
  AVSI/ShuntInsertionResidual-v0: *avsi
  AVSI/DilationResidual-v0:
    <<: *avsi
    eval_freq: 5000
