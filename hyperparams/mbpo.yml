# MBPO (sb3_hip3.baselines.MBPO; Janner et al., 2019, "When to Trust Your Model") hyper-parameters, rl-zoo style:
# SAC on real and short model-rollout data, the model learned online from scratch (no dataset).
# Keys: MBPO's constructor arguments (SAC's, less replay_buffer_class) and `n_timesteps`, `eval_freq`, `n_eval_episodes`.
#
# `paper`: MBPO's own values, from the paper's hyper-parameter table (Appendix C) and the authors' configs
# (jannerm/mbpo: examples/config/<env>/0.py, examples/development/base.py), with HiP3's online budget (Table 6(b),
# 100 epochs x 1000 steps) instead of MBPO's 125 / 400 / 300 epochs. A novel-task id uses its base env's block.
# `mini` / `smoke`: the budgets of hip3.yml's preset (the benchmark compares every method at equal budget).
# `sb3_hip3.benchmark` gives MBPO hip3.yml's budget keys at every preset (gradient_steps, model_train_freq,
# rollout_batch_size, model_retain_epochs, real_ratio), so its `paper` MBPO has HiP3's 15 / 20 updates per step, not
# the 20 / 40 here; `mini`'s values here are those.

paper: &paper
  n_timesteps: 100000
  policy: 'MlpPolicy'
  policy_kwargs: "dict(net_arch=[256, 256])"   # the authors' SAC: 2 x 256 (M = 256)
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  # The authors' configs also fix the target entropy (Hopper -1, HalfCheetah -3, Walker2d -3); kept at SB3's -dim(A)
  # here, as for every other method.
  ent_coef: 'auto'
  learning_starts: 5000            # n_initial_exploration_steps, random actions
  # The model: 7 members, 5 elites, 4 x 200 swish units; every fit trains until early stopping on the holdout split.
  ensemble_kwargs: "dict(n_models=7, n_elites=5, hidden_sizes=(200, 200, 200, 200))"
  model_fit_kwargs: "dict(max_epochs=None)"
  model_train_freq: 250
  rollout_batch_size: 100000       # M = 400 model rollouts per env step, 250 steps at a time
  model_retain_epochs: 1
  real_ratio: 0.05
  eval_freq: 1000                  # one evaluation per epoch
  n_eval_episodes: 10              # PROTOCOL.md: mean of 10 deterministic episodes

# gradient_steps is G, the policy updates per env step; rollout_schedule is (min_epoch, max_epoch, min_k, max_k) of the
# model horizon k, as sb3_hip3.baselines.mbpo.MBPO_ROLLOUT_SCHEDULES.
Hopper-v4:
  <<: *paper
  gradient_steps: 20
  rollout_schedule: [20, 100, 1, 15]   # k from 1 to 15 over epochs 20 -> 100 (the paper; the authors' config: 20 -> 150)

HalfCheetah-v4:
  <<: *paper
  gradient_steps: 40
  rollout_schedule: [20, 100, 1, 1]    # k = 1

Walker2d-v4:
  <<: *paper
  gradient_steps: 20
  rollout_schedule: [20, 100, 1, 1]    # k = 1

# hip3.yml's mini budget: 10,000 real steps with 5 updates each, its networks and ensemble, 5,000 model rollouts every
# 1,000 steps. The warm-up is sac.yml's. Ten epochs never reach epoch 20, so Hopper's k stays 1, as in the benchmark.
mini:
  n_timesteps: 10000
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128))"
  model_fit_kwargs: "dict(max_epochs=None)"   # early stopping (the model fit is never cut short)
  learning_starts: 1000
  gradient_steps: 5
  model_train_freq: 1000
  rollout_batch_size: 5000
  model_retain_epochs: 5
  eval_freq: 1000
  n_eval_episodes: 10

# hip3.yml's midi budget: 30,000 real steps with 5 updates each.
midi:
  n_timesteps: 30000
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128))"
  learning_starts: 1000
  gradient_steps: 5
  model_train_freq: 1000
  rollout_batch_size: 10000
  model_retain_epochs: 5

# hip3.yml's smoke budget (seconds, for tests): 300 real steps with 1 update each, 100 model rollouts every 100 steps.
smoke:
  n_timesteps: 300
  policy_kwargs: "dict(net_arch=[32, 32])"
  ensemble_kwargs: "dict(n_models=3, n_elites=2, hidden_sizes=(32, 32))"
  batch_size: 32
  learning_starts: 100
  gradient_steps: 1
  model_train_freq: 100
  rollout_batch_size: 100
  eval_freq: 150
  n_eval_episodes: 1
