# MOSAIC (sb3_hip3.MOSAIC, Algorithm 2) hyper-parameters, rl-zoo style: one reference vector's policy trained in the
# learned model. Keys: MOSAIC's constructor arguments, `n_timesteps`, and the model env's `rollout_length` (horizon),
# `rollout_batch_size` (its n_envs) and `ensemble_kwargs` (how to fit the ensemble).
#
# `paper` is Table 6(a); the env blocks merge it. `mini` / `smoke` override keys of the env block.
# `python zoo_configs/train.py --algo mosaic --env sb3_hip3/ModelEnv-v0` trains it with rl-zoo3 (zoo_configs/README.md).

paper: &paper
  policy: 'MlpPolicy'
  policy_kwargs: "dict(net_arch=[256, 256])"
  # One policy's share of the offline stage: (Tg + 2 Tl) Te = (180 + 2 x 10) x 1000 = 200K gradient steps, one per
  # model VecEnv step; SB3 counts rollout_batch_size transitions per step: 200K x 50.
  n_timesteps: !!float 1e7
  reference_vector: [0.5, 0.5]    # the middle one of Eq. 3's five with (tau_a, tau_b) = (0.1, 0.9)
  # Table 6(a) literally; it never binds on the cosine scale. MOSAIC's default, and mini / smoke, use cos(10 deg) = 0.985
  # (README, "MOSAIC").
  constraint_threshold: -0.999
  kappa: 1.5                      # not in Table 6: P3's temperature of u_hat = exp(-u / kappa)
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005                      # midi / mini / smoke scale it with their budgets, capped at 0.02, as hip3.yml's offline_tau
  gradient_steps: 1               # "updates per step 1"
  ent_coef: 'auto'
  rollout_batch_size: 50
  ensemble_kwargs: "dict(n_models=7, n_elites=5, hidden_sizes=(200, 200, 200, 200))"

Hopper-v4: &hopper
  <<: *paper
  rollout_length: 5

HalfCheetah-v4:
  <<: *paper
  rollout_length: 3

Walker2d-v4:
  <<: *paper
  rollout_length: 1

# The model as a gymnasium env, for rl-zoo3: a saved ensemble and the dataset whose states start the rollouts
# (make both as zoo_configs/README.md shows; override the paths with --env-kwargs). `rollout_length` is its horizon.
sb3_hip3/ModelEnv-v0:
  <<: *hopper
  env_kwargs:
    ensemble_path: 'hopper-random-ensemble.pt'
    dataset_path: 'hopper-random.npz'
    env_id: 'Hopper-v4'
    seed: 0

midi:
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128))"
  n_timesteps: 2000000            # (36 + 2 x 2) x 1000 = 40,000 steps of 50 rollouts, hip3.yml's midi share
  tau: 0.02
  constraint_threshold: 0.985

mini:
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128))"
  n_timesteps: 200000             # (18 + 2 x 1) x 200 = 4,000 steps of 50 rollouts, hip3.yml's mini share
  tau: 0.02
  constraint_threshold: 0.985

smoke:
  policy_kwargs: "dict(net_arch=[32, 32])"
  ensemble_kwargs: "dict(n_models=3, n_elites=2, hidden_sizes=(32, 32))"
  n_timesteps: 1000               # 100 steps of 10 rollouts
  tau: 0.02
  rollout_batch_size: 10
  batch_size: 32
  constraint_threshold: 0.985
