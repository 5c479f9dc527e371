# MOPO + MBPO hyper-parameters, rl-zoo style: MOPO (sb3_hip3.baselines.MOPO; Yu et al., 2020) trains SAC offline on
# the ensemble fitted to the dataset, with reward r_hat - lambda u, then MBPO (MBPO.from_offline) fine-tunes that policy
# and the same ensemble online.
# Keys: mbpo.yml's (the online stage; the SAC settings policy_kwargs, learning_rate, batch_size, gamma, tau, ent_coef and
# target_entropy, and model_fit_kwargs, serve both stages) and the offline stage's:
#   penalty_coef, offline_rollout_length  lambda and h; when unset, MOPO_CONFIGS' values for the dataset
#                                         (sb3_hip3.baselines.mopo, the authors' D4RL configs), e.g. hopper-random (5, 1.0)
#   offline_rollout_batch_size            parallel model rollouts (the model VecEnv's n_envs), hip3.yml's
#   offline_updates                       SAC gradient updates, one per model VecEnv step: HiP3's n (Tg + 2 Tl) Te
#
# `paper`: the offline budget of hip3.yml's Table 6(a) (MOPO itself runs 1,000 epochs of 1,000 updates, each on about 50
# new model rollouts: 50,000 every 1,000 updates) and mbpo.yml's online stage, which starts from the offline policy and
# needs no warm-up. `mini` / `smoke`: the budgets of hip3.yml's preset.
# The ensemble's uncertainty is MOPO's own, u = max_i ||sigma_i|| (`uncertainty='aleatoric'`), for which the
# authors tuned lambda; HiP3's default ("total") is larger off the data and would make MOPO more pessimistic.

paper: &paper
  n_timesteps: 100000
  policy: 'MlpPolicy'
  policy_kwargs: "dict(net_arch=[256, 256])"
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  ent_coef: 'auto'
  ensemble_kwargs: "dict(n_models=7, n_elites=5, hidden_sizes=(200, 200, 200, 200), uncertainty='aleatoric')"
  model_fit_kwargs: "dict(max_epochs=None)"   # the offline fit and every online refit: early stopping, no epoch cap

  # ---- offline: MOPO
  offline_rollout_batch_size: 50
  offline_updates: 1000000         # 5 x (180 + 2 x 10) x 1000
  offline_tau: 0.005               # hip3.yml's: scaled up as the offline budget is cut, capped at 0.02

  # ---- online: MBPO, as mbpo.yml
  learning_starts: 0
  model_train_freq: 250
  rollout_batch_size: 100000
  model_retain_epochs: 1
  real_ratio: 0.05
  eval_freq: 1000
  n_eval_episodes: 10

Hopper-v4:
  <<: *paper
  gradient_steps: 20
  rollout_schedule: [20, 100, 1, 15]

HalfCheetah-v4:
  <<: *paper
  gradient_steps: 40
  rollout_schedule: [20, 100, 1, 1]

Walker2d-v4:
  <<: *paper
  gradient_steps: 20
  rollout_schedule: [20, 100, 1, 1]

# hip3.yml's midi budget: offline 5 x (36 + 2 x 2) x 1000 = 200,000 updates; online 30,000 real steps with 5 updates each.
midi:
  n_timesteps: 30000
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128), uncertainty='aleatoric')"
  offline_updates: 200000
  offline_tau: 0.02
  gradient_steps: 5
  model_train_freq: 1000
  rollout_batch_size: 10000
  model_retain_epochs: 5

# hip3.yml's mini budget: offline 5 x (18 + 2 x 1) x 200 = 20,000 updates; online 10,000 real steps with 5 updates each.
mini:
  n_timesteps: 10000
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128), uncertainty='aleatoric')"
  model_fit_kwargs: "dict(max_epochs=None)"   # early stopping (the model fit is never cut short)
  offline_updates: 20000
  offline_tau: 0.02
  gradient_steps: 5
  model_train_freq: 1000
  rollout_batch_size: 5000
  model_retain_epochs: 5
  eval_freq: 1000
  n_eval_episodes: 10

# hip3.yml's smoke budget: offline 2 x (2 + 2 x 1) x 25 = 200 updates of 10 rollouts; online 300 real steps.
smoke:
  n_timesteps: 300
  policy_kwargs: "dict(net_arch=[32, 32])"
  ensemble_kwargs: "dict(n_models=3, n_elites=2, hidden_sizes=(32, 32), uncertainty='aleatoric')"
  batch_size: 32
  offline_rollout_batch_size: 10
  offline_updates: 200
  offline_tau: 0.02
  gradient_steps: 1
  model_train_freq: 100
  rollout_batch_size: 100
  eval_freq: 150
  n_eval_episodes: 1
