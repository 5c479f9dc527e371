# HiP3 (sb3_hip3 HiP3, Algorithm 1) hyper-parameters, rl-zoo style.
#
# `paper` is Table 6 of the paper; every env block merges it and sets the per-env values. A novel-task id
# (HopperNovel-v4, ...) uses its base env's block. The `mini` and `smoke` presets override keys of the env block:
# sb3_hip3.hyperparameters.load_hyperparams("hip3", "Hopper-v4", preset="mini").
# Keys are exactly the HiP3 constructor's; values the paper does not give are marked "not in Table 6".

paper: &paper
  # ---- both stages: 2 hidden layers of 256 units, Adam, SAC with auto-tuned alpha (Table 6 a and b)
  policy: 'MlpPolicy'
  policy_kwargs: "dict(net_arch=[256, 256])"
  learning_rate: !!float 3e-4     # also SAC's alpha learning rate
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  # MOSAIC's target networks (Table 6(a)). A preset that cuts the offline updates per reference vector by a factor f
  # multiplies it by f, toward Table 6's ~10 target time constants 1 / (tau (1 - gamma)) before the switch, but never
  # above 0.02: on the mini Hopper model 0.05 already overestimates beyond any reachable return and 0.1 / 0.25 diverge
  # (benchmarks/results/offline_tau.md). MOPO's offline stage, on the same budget, uses it too.
  offline_tau: 0.005
  # Not in Table 6: MOSAIC's temperature learning rate (MOSAIC only: MOPO's and the LS pool's SACs keep SAC's); null:
  # learning_rate.
  # Adam moves log alpha by at most about its rate per update: Table 6's 200,000 updates per vector at 3e-4 reach 60
  # nats, mini's 4,000 only 1.2 (every mini vector's alpha stopped at exp(-1.2) = 0.30; midi's fell at that rate to
  # its end: benchmarks/results/switch/action-gradient*.md). A preset that cuts the updates per vector by f
  # multiplies the rate by f (60 nats again), capped at 0.015 (mini's; stable: benchmarks/results/offline_alpha.md).
  offline_ent_coef_learning_rate: null
  ent_coef: 'auto'
  max_ent_coef: 1.0               # "Max SAC alpha", both stages (offline: in MOSAIC's normalized-reward units)
  # Not in Table 6: what each arm's online SAC maximizes. 'reward' is Alg. 1 line 27; 'tradeoff' keeps the arm's
  # reference-vector trade-off online (r + w u_hat, critic Q_r + w Q_u). Measured: benchmarks/results/switch.
  online_objective: 'reward'
  # Not in the paper: c in "each arm's online actor climbs Q + c u_hat" (u_hat of the online model); 0: Alg. 1.
  uncertainty_brake: 0.0
  # Not in the paper: after each online update the trained arm's actor moves anchor_coef of the way back to its pool
  # policy, the fraction falling to 0 over anchor_steps real steps (null: constant). 0: Alg. 1.
  anchor_coef: 0.0
  # Not in the paper: each arm's online actor climbs Q - behaviour_anchor mean|Q| |a - mu_0(s)|^2, mu_0 its pool
  # policy's action (TD3+BC's regularizer; its own weight is 0.4), falling to 0 over anchor_steps too. 0: Alg. 1.
  behaviour_anchor: 0.0
  # Not in the paper: weight of CQL(H)'s penalty on each arm's online critic loss, falling to 0 over anchor_steps
  # too (the critics otherwise value the action box's corners no batch holds). 0: Alg. 1.
  conservative_coef: 0.0
  anchor_steps: null
  # Not in the paper: each top-K policy also joins the bandit as it was at the switch, never trained and acting
  # deterministically, beside its fine-tuned copy (policy expansion, PEX); the bandit picks the policy, a pair test
  # kept or copy; false: Alg. 1's K fine-tuned arms.
  keep_pool_policies: false
  # Not in the paper: the bandit chooses every this many real steps (and at each episode's start), its choice acts
  # for those steps and is rewarded with their discounted return; 1: a choice per step (Alg. 1 lines 23, 25).
  bandit_horizon: 1
  # Not in the paper: the bandit's first observations are the top-K selection's real rollouts (topk_method 'online'),
  # cut into the choices it would hold; false: a fresh bandit (Alg. 1 line 16).
  warm_start_bandit: false
  # Not in the paper: with keep_pool_policies, a copy's episode returns are measured on every n-th real episode only,
  # in which it acts deterministically for its first topk_horizon steps (whole episodes with topk_finalists), as its
  # kept policy's were (0: on every episode, as it explored); deployment compares each side's last deployment_window
  # returns, on the measure that ranked the top K.
  deployment_test_every: 0
  deployment_window: 10
  # Not in the paper: with keep_pool_policies, deployment acts with the bandit's choice per state ('bandit', Alg. 1)
  # or in every state with the one policy whose deployed side has the best recent episode returns ('returns').
  deployment_choice: 'bandit'
  # Alg. 1 line 6 ("Initialize a policy") is silent: 0 keeps SB3's initialization; n > 0 starts every reference
  # vector's policy from n steps of behaviour cloning on the dataset (P3's initialization), beside the offline budget.
  bc_steps: 0
  # Not in the paper (Alg. 1 line 6 again): n > 0 trains one policy n blocks toward the middle vector and starts every
  # reference vector's policy from it, so each pool policy's lineage holds n more blocks; 0: each vector anew.
  shared_start_blocks: 0
  # Not in the paper: rate of a Polyak average of each vector's actor weights (per actor step) that its snapshots
  # hold instead of the last weights; 0: the last weights (Alg. 1 line 12). Measured: benchmarks/results/pool_noise.md.
  snapshot_averaging: 0.0
  # Not a setting of the paper, how it is computed: 'process' trains each reference vector alone, 'batched' all of
  # them in one process as one batched network (sb3_hip3.mosaic.lockstep; benchmarks/results/pool.md).
  pool_trainer: 'process'
  # Not in the paper: 'data' starts each vector's critics at the data's mean returns instead of 0 (SB3's, Alg. 2).
  # Measured (benchmarks/results/mini-ablation-critic_start, 3 seeds x 2 tasks per cell): better on HalfCheetah
  # random, where only from the data do the vectors steer; worse on Hopper random and medium-replay; each within the
  # seeds' spread. Every preset keeps Alg. 2's start.
  critic_init: 'zero'
  # MBPO's model (Table 2): 7 members, 5 elites, 4 x 200 swish units.
  ensemble_kwargs: "dict(n_models=7, n_elites=5, hidden_sizes=(200, 200, 200, 200))"
  # Every ensemble fit (offline on the dataset, online on D_E): MBPO's early stopping, no epoch cap.
  model_fit_kwargs: "dict(max_epochs=None)"
  model_eval_horizon: 100         # not in Table 6: length of the model rollouts that score each snapshot

  # ---- offline stage, Table 6(a)
  n_reference_vectors: 5
  tau_a: 0.1
  tau_b: 0.9
  epsilon: 0.05                   # not in Table 6: P3's step for the neighbour vectors v+/- (Alg. 1 line 8)
  # "Environment steps 5 x (180K + 2 x 10K)" = n (Tg + 2 Tl) Te, and Alg. 1 adds one policy per local block:
  # n x 2 x Tl = 100 offline policies, so Tl = 10, Te = 1000, Tg = 180.
  n_global_blocks: 180            # Tg
  n_local_blocks: 10              # Tl
  block_steps: 1000               # Te, in model VecEnv steps; one gradient update each ("updates per step 1")
  n_offline_policies: 100         # K_off: every policy Alg. 1 produces
  offline_rollout_batch_size: 50  # parallel model rollouts (the model VecEnv's n_envs)
  # Not in Table 6: temperature of u_hat = exp(-u / kappa). 'auto': median u_hat 0.5 on the dataset, whatever the
  # env's units of u (benchmarks/results/uncertainty.md; P3's fixed 1.5 saturates u_hat on HalfCheetah).
  kappa: 'auto'
  # Table 6(a) literally. On the paper's cosine scale it never binds (cos(J, v) >= 0 for objectives in [0, 1]^2), so
  # the correction stage never runs; MOSAIC's default and the mini / smoke presets use cos(10 deg) = 0.985 instead
  # (README, "MOSAIC").
  constraint_threshold: -0.999
  n_model_eval_rollouts: 50       # not in Table 6: model rollouts measuring each policy's (J_r, J_u)

  # ---- online stage, Table 6(b)
  n_timesteps: 100000             # 100 epochs x 1000 environment steps; the top-K rollouts count against it
  n_online_policies: 5            # K_on
  # Top-K by online rollouts (A.15, Table 10); the paper's n and h are missing from its text ("setting and").
  topk_method: 'online'
  topk_rollouts: 1
  topk_horizon: 100
  # Not in the paper: a second selection stage, the topk_finalists best playing topk_finalist_episodes whole episodes
  # each, the top K ranked by those (0: one stage, Alg. 1 line 15).
  topk_finalists: 0
  topk_finalist_episodes: 2
  fqe_kwargs: "dict(n_steps=2000)"    # topk_method fqe only (Table 10): FQE steps per pool policy, not in Table 6
  bandit: 'linucb'
  # Not in Table 6: omega (confidence weight, Eq. 8) and the learning rate gamma < 1 of Eq. 9.
  bandit_kwargs: "dict(omega=1.0, learning_rate=0.1)"
  model_train_freq: 500           # S_M
  model_retain_epochs: 5
  online_rollout_length: 1
  online_rollout_batch_size: 50000
  real_ratio: 0.05                # not in Table 6: MBPO's share of real transitions in a batch
  eval_freq: 1000                 # one evaluation per epoch
  n_eval_episodes: 10             # PROTOCOL.md: mean of 10 deterministic episodes

Hopper-v4:
  <<: *paper
  offline_rollout_length: 5
  gradient_steps: 15              # online updates per step

HalfCheetah-v4:
  <<: *paper
  offline_rollout_length: 3
  gradient_steps: 15

Walker2d-v4:
  <<: *paper
  offline_rollout_length: 1
  gradient_steps: 20

# Hours on 2 CPU cores: the largest budget these machines afford for the Hopper cells. Offline: 5 x (36 + 2 x 2) x 1000
# = 200,000 MOSAIC updates (40,000 per vector, 1/5 of Table 6's: offline_tau x 5, capped, and the offline temperature's
# rate x 5) and 20 policies; online: 30,000 real steps with 5 updates each.
midi:
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128))"
  n_global_blocks: 36
  n_local_blocks: 2
  block_steps: 1000
  n_offline_policies: 20
  offline_tau: 0.02               # 0.005 x 5 = 0.025, capped at 0.02 (see the paper block)
  offline_ent_coef_learning_rate: 0.0015  # 3e-4 x 5 (see the paper block)
  constraint_threshold: 0.985     # cos(10 deg), see the paper block
  n_timesteps: 30000
  n_online_policies: 3
  topk_horizon: 500               # cut at 100 steps the rollouts rank a policy that moves and then falls above one that stays up:
                                  # 500 picks the whole-episode best in 5 of 6 mini pools, for ~2,000 real steps (benchmarks/results/topk)
  # Not in the paper, by measurement: one cut rollout misranks the top of a strong pool (midi seed 0's first choice
  # scores 11.8 alone, its next two 22.8 and 27.8; the 3 best each playing 2 whole episodes rank them 22.8, 27.8,
  # 11.8: benchmarks/results/topk_replay-midi*.md); mini-ablation-finalists: same 27.5 +- 7.0 vs 22.9 +- 7.0.
  topk_finalists: 3
  topk_finalist_episodes: 2
  fqe_kwargs: "dict(n_steps=1000)"
  model_train_freq: 1000
  online_rollout_batch_size: 10000
  gradient_steps: 5
  # Not in the paper, by measurement (benchmarks/results/mini-ablation-arms, mini, Hopper random, 3 seeds): each top-K
  # policy kept beside its fine-tuned copy and deployed until the copy's episodes earn more, the bandit's choice held
  # for 100 steps and warm-started from the selection rollouts: same task 22.0 +- 9.0 against Alg. 1's 14.6 +- 14.7,
  # novel 13.5 +- 4.3 against 6.1 +- 1.3, higher in 6 of 6 seeds. The paper block keeps Alg. 1.
  keep_pool_policies: true
  bandit_horizon: 100
  warm_start_bandit: true
  # Not in the paper, by measurement (benchmarks/results/mini-ablation-k, Hopper random, 3 seeds): with K_on = 3 the
  # bandit's per-state choice between kept policies wanders (same 7.7 +- 3.7, novel 17.8 +- 7.7); deployed on episode
  # returns K = 3 scores K = 1's 22.9 +- 7.0 / 24.1 +- 6.8 in every seed. Fine-tuning still follows the bandit.
  deployment_choice: 'returns'

# Minutes on 2 CPU cores: the whole pipeline, scaled (PROTOCOL.md). Offline: 5 x (18 + 2 x 1) x 200 = 20,000 MOSAIC
# updates (4,000 per vector, 1/50 of Table 6's: offline_tau x 50, capped, and the offline temperature's rate x 50) and 10
# policies; online: 10,000 real steps with 5 updates each. The online tau and temperature rate stay SAC's: 50,000 online
# updates are SAC's usual regime for them.
mini:
  policy_kwargs: "dict(net_arch=[128, 128])"
  ensemble_kwargs: "dict(n_models=5, n_elites=3, hidden_sizes=(128, 128, 128))"
  model_eval_horizon: 50
  n_global_blocks: 18
  n_local_blocks: 1
  block_steps: 200
  n_offline_policies: 10
  offline_tau: 0.02               # 0.005 x 50 = 0.25 diverges: capped at 0.02 (see the paper block)
  offline_ent_coef_learning_rate: 0.015  # 3e-4 x 50 (see the paper block)
  constraint_threshold: 0.985     # cos(10 deg), see the paper block
  n_model_eval_rollouts: 20
  n_timesteps: 10000
  # K_on by measurement (benchmarks/results/mini-ablation-k, Hopper random, 3 seeds; session 22, these settings):
  # K = 1 same 22.9 +- 7.0, novel 24.1 +- 6.8 vs K = 3 7.7 +- 3.7 and 17.8 +- 7.7 (the bandit deploys a per-state
  # mix of the kept policies that wanders); K = 3 deployed on returns scores K = 1's in every seed. Table 6: 5.
  n_online_policies: 1
  topk_horizon: 500               # cut at 100 steps the rollouts rank a policy that moves and then falls above one that stays up:
                                  # 500 picks the whole-episode best in 5 of 6 mini pools, for ~2,000 real steps (benchmarks/results/topk)
  # Not in the paper, by measurement (benchmarks/results/mini-ablation-finalists, Hopper random, 3 seeds): the 3 best
  # by the cut rollouts each play 2 whole episodes, the top K ranked by those: same 27.5 +- 7.0 vs 22.9 +- 7.0 (one
  # seed 32.0 vs 18.3, five runs equal), novel equal, for 2,400-3,800 more selection steps.
  topk_finalists: 3
  topk_finalist_episodes: 2
  fqe_kwargs: "dict(n_steps=500)"
  model_train_freq: 1000
  online_rollout_batch_size: 5000
  gradient_steps: 5
  # Not in the paper, by measurement (benchmarks/results/mini-ablation-arms, mini, Hopper random, 3 seeds): each top-K
  # policy kept beside its fine-tuned copy and deployed until the copy's episodes earn more, the bandit's choice held
  # for 100 steps and warm-started from the selection rollouts: same task 22.0 +- 9.0 against Alg. 1's 14.6 +- 14.7,
  # novel 13.5 +- 4.3 against 6.1 +- 1.3, higher in 6 of 6 seeds. The paper block keeps Alg. 1.
  keep_pool_policies: true
  bandit_horizon: 100
  warm_start_bandit: true
  eval_freq: 1000
  n_eval_episodes: 10             # PROTOCOL.md
  # Per env (overrides the keys above there):
  HalfCheetah-v4:
    # HalfCheetah never terminates: the second stage would take 10 x 500 + 3 x 2 x 1000 = 11,000 real steps, more
    # than the 10,000 of the budget; and what it corrects, a cut rollout rating a policy that falls later, cannot
    # happen where no episode ends early. One stage: 5,000 steps. The cut stays at 500: on medium-replay's pools,
    # whose policies run, 100 steps rank the whole episodes at spearman 0.18-0.25 and pick a top policy worth -168 /
    # 269 against 500's 156 / 372 (novel / same; benchmarks/results/topk-halfcheetah). On random's pools, where none
    # runs, 100 picks what 500 picks and leaves the copies 4,000 more steps (mini-ablation-horizon).
    topk_finalists: 0

# Seconds: tests. Offline 2 x (2 + 2 x 1) x 25 = 200 model steps and 4 policies; online 300 real steps.
smoke:
  policy_kwargs: "dict(net_arch=[32, 32])"
  ensemble_kwargs: "dict(n_models=3, n_elites=2, hidden_sizes=(32, 32))"
  model_eval_horizon: 10
  batch_size: 32
  n_reference_vectors: 2
  n_global_blocks: 2
  n_local_blocks: 1
  block_steps: 25
  n_offline_policies: 4
  offline_tau: 0.02               # capped (see the paper block)
  offline_ent_coef_learning_rate: 0.015  # capped (see the paper block)
  offline_rollout_batch_size: 10
  constraint_threshold: 0.985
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
