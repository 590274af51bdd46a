# TD3 on the residual AVSI envs (avsi-train residual --algo td3).
#
# RL Baselines3 Zoo's hyperparameter format: see sac.yml for how avsi-train and RL Zoo
# read it (learning_starts = baseline warm-up transitions in avsi-train).
# noise_type / noise_std: Gaussian exploration on the residual (before alpha).

AVSI/InsertionResidual-v0: &insertion
  n_timesteps: !!float 2e5
  policy: MlpPolicy
  n_envs: 2
  env_kwargs:
    perception: oracle
    randomize: true
    noise: true
  learning_rate: !!float 3e-4
  buffer_size: 200000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.995
  tau: 0.005
  train_freq: 1
  gradient_steps: -1
  policy_delay: 2
  noise_type: normal
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
  callback: train.residual.ZeroResidualInit

AVSI/ShuntInsertionResidual-v0:
  <<: *insertion
  n_timesteps: !!float 3e5

AVSI/DilationResidual-v0:
  <<: *insertion
  n_timesteps: !!float 5e4
  learning_starts: 1000
  gamma: 0.99

avsi-train:
  AVSI/InsertionResidual-v0: &avsi
    critic_warmup_steps: 1000
    eval_freq: 10000
    eval_episodes: 20
    checkpoint_freq: 20000
  AVSI/ShuntInsertionResidual-v0: *avsi
  AVSI/DilationResidual-v0:
    <<: *avsi
    eval_freq: 5000
