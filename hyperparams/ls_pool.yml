# Linear-scalarization pool (sb3_hip3.baselines.LinearScalarizationPool; the paper's DiME-style comparison, A.7)
# hyper-parameters, rl-zoo style: HiP3 with each offline job training SB3's SAC on r_hat - lambda_i u (MOPO's reward,
# one lambda_i of `penalties` per job) instead of MOSAIC toward a reference vector; everything else is HiP3's.
#
# Keys: hip3.yml's, with `penalties` in place of the reference-vector keys (n_reference_vectors, tau_a, tau_b, epsilon,
# constraint_threshold), which SAC jobs do not use; the number of penalties is the number of jobs. Every value is
# hip3.yml's of the same preset, and each preset has as many penalties as hip3.yml has reference vectors, so both get
# the same offline budget n (Tg + 2 Tl) Te; see hip3.yml for where each value comes from.

paper: &paper
  # ---- both stages
  policy: 'MlpPolicy'
  policy_kwargs: "dict(net_arch=[256, 256])"
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  offline_tau: 0.005              # hip3.yml's: scaled up as the offline budget is cut, capped at 0.02
  offline_ent_coef_learning_rate: null  # MOSAIC's only: the LS pool's SACs keep SAC's temperature rate
  ent_coef: 'auto'
  max_ent_coef: 1.0               # online only: the offline jobs are SB3's SAC, which has no cap
  online_objective: 'reward'      # its SAC arms have no Q_u critic: SAC on the reward either way
  uncertainty_brake: 0.0          # hip3.yml's
  anchor_coef: 0.0                # hip3.yml's
  behaviour_anchor: 0.0
  conservative_coef: 0.0          # hip3.yml's
  anchor_steps: null
  keep_pool_policies: false       # hip3.yml's
  bandit_horizon: 1               # hip3.yml's
  warm_start_bandit: false        # hip3.yml's
  deployment_test_every: 0        # hip3.yml's
  deployment_window: 10           # hip3.yml's
  deployment_choice: 'bandit'     # hip3.yml's
  bc_steps: 0                     # hip3.yml's
  shared_start_blocks: 0          # hip3.yml's; the LS pool's jobs differ in their penalty alone
  snapshot_averaging: 0.0         # hip3.yml's
  pool_trainer: 'process'         # hip3.yml's; lockstep training is MOSAIC's, the LS pool's learners are SACs
  critic_init: 'zero'             # hip3.yml's; the data start is MOSAIC's
  ensemble_kwargs: "dict(n_models=7, n_elites=5, hidden_sizes=(200, 200, 200, 200))"
  model_fit_kwargs: "dict(max_epochs=None)"
  model_eval_horizon: 100

  # ---- offline stage: 5 SAC jobs of (180 + 2 x 10) blocks of 1000 model steps, 100 snapshots
  # From no pessimism to MOPO's strongest D4RL penalty (sb3_hip3.baselines.ls_pool.DEFAULT_PENALTIES).
  penalties: [0.0, 0.5, 1.0, 2.5, 5.0]
  n_global_blocks: 180
  n_local_blocks: 10
  block_steps: 1000
  n_offline_policies: 100
  offline_rollout_batch_size: 50
  kappa: 'auto'                   # only scores the snapshots' J_u = model rollouts of exp(-u / kappa), as HiP3's
  n_model_eval_rollouts: 50

  # ---- online stage, as HiP3's
  n_timesteps: 100000
  n_online_policies: 5
  topk_method: 'online'
  topk_rollouts: 1
  topk_horizon: 100
  topk_finalists: 0               # hip3.yml's
  topk_finalist_episodes: 2       # hip3.yml's
  fqe_kwargs: "dict(n_steps=2000)"    # topk_method fqe only (Table 10): FQE steps per pool policy, not in Table 6
  bandit: 'linucb'
  bandit_kwargs: "dict(omega=1.0, learning_rate=0.1)"
  model_train_freq: 500
  model_retain_epochs: 5
  online_rollout_length: 1
  online_rollout_batch_size: 50000
  real_ratio: 0.05
  eval_freq: 1000
  n_eval_episodes: 10

Hopper-v4:
  <<: *paper
  offline_rollout_length: 5
  gradient_steps: 15

HalfCheetah-v4:
  <<: *paper
  offline_rollout_length: 3
  gradient_steps: 15

Walker2d-v4:
  <<: *paper
  offline_rollout_length: 1
  gradient_steps: 20

# hip3.yml's midi: offline 5 x (36 + 2 x 2) x 1000 = 200,000 SAC updates and 20 policies; online 30,000 real steps with
# 5 updates each.
midi:
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128))"
  n_global_blocks: 36
  n_local_blocks: 2
  block_steps: 1000
  n_offline_policies: 20
  offline_tau: 0.02
  offline_ent_coef_learning_rate: 0.0015  # hip3.yml's (its SACs keep SAC's rate)
  n_timesteps: 30000
  n_online_policies: 3
  topk_horizon: 500               # as hip3.yml's (benchmarks/results/topk)
  topk_finalists: 3               # as hip3.yml's (benchmarks/results/topk_replay-midi*.md, mini-ablation-finalists)
  topk_finalist_episodes: 2
  fqe_kwargs: "dict(n_steps=1000)"
  model_train_freq: 1000
  online_rollout_batch_size: 10000
  gradient_steps: 5
  keep_pool_policies: true        # as hip3.yml's (benchmarks/results/mini-ablation-arms)
  bandit_horizon: 100
  warm_start_bandit: true
  deployment_choice: 'returns'    # as hip3.yml's (benchmarks/results/mini-ablation-k)

# hip3.yml's mini: offline 5 x (18 + 2 x 1) x 200 = 20,000 SAC updates and 10 policies; online 10,000 real steps with 5
# updates each. The paper's five penalties.
mini:
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128))"
  model_fit_kwargs: "dict(max_epochs=None)"   # early stopping (the model fit is never cut short)
  model_eval_horizon: 50
  n_global_blocks: 18
  n_local_blocks: 1
  block_steps: 200
  n_offline_policies: 10
  n_model_eval_rollouts: 20
  n_timesteps: 10000
  n_online_policies: 1             # as hip3.yml's (benchmarks/results/mini-ablation-k)
  topk_horizon: 500               # as hip3.yml's (benchmarks/results/topk)
  topk_finalists: 3               # as hip3.yml's (benchmarks/results/mini-ablation-finalists)
  topk_finalist_episodes: 2
  fqe_kwargs: "dict(n_steps=500)"
  model_train_freq: 1000
  online_rollout_batch_size: 5000
  gradient_steps: 5
  keep_pool_policies: true        # as hip3.yml's (benchmarks/results/mini-ablation-arms)
  bandit_horizon: 100
  warm_start_bandit: true
  eval_freq: 1000
  n_eval_episodes: 10
  offline_tau: 0.02
  offline_ent_coef_learning_rate: 0.015  # hip3.yml's (its SACs keep SAC's rate)
  HalfCheetah-v4:
    topk_finalists: 0             # as hip3.yml's: the second stage does not fit mini's budget there

# hip3.yml's smoke: offline 2 x (2 + 2 x 1) x 25 = 200 model steps and 4 policies; online 300 real steps. Two penalties
# for hip3.yml's two reference vectors, the extremes as theirs are.
smoke:
  policy_kwargs: "dict(net_arch=[32, 32])"
  ensemble_kwargs: "dict(n_models=3, n_elites=2, hidden_sizes=(32, 32))"
  model_eval_horizon: 10
  batch_size: 32
  penalties: [0.0, 5.0]
  n_global_blocks: 2
  n_local_blocks: 1
  block_steps: 25
  offline_tau: 0.02
  offline_ent_coef_learning_rate: 0.015  # hip3.yml's (its SACs keep SAC's rate)
  n_offline_policies: 4
  offline_rollout_batch_size: 10
  n_model_eval_rollouts: 4
  n_timesteps: 300
  n_online_policies: 2
  topk_horizon: 10
  fqe_kwargs: "dict(n_steps=50, hidden_sizes=(32, 32))"
  model_train_freq: 100
  model_retain_epochs: 1
  online_rollout_batch_size: 100
  gradient_steps: 1
  eval_freq: 150
  n_eval_episodes: 1
