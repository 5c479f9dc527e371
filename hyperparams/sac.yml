# SB3 SAC trained online from scratch (the "SAC" baseline of PROTOCOL.md), rl-zoo style. rl-zoo3 reads this file as
# it is (`-conf hyperparams/sac.yml`, the paper preset), which is why the novel-task ids have blocks of their own.
#
# `paper`: rl-zoo's MuJoCo SAC settings (SB3's SAC defaults, learning_starts 10000) with the online budget of
# Table 6(b), 100 epochs x 1000 steps, and its 2 x 256 networks. `mini` / `smoke` override keys of the env block.

paper: &paper
  n_timesteps: 100000
  policy: 'MlpPolicy'
  policy_kwargs: "dict(net_arch=[256, 256])"
  learning_starts: 10000

Hopper-v4:
  <<: *paper
HalfCheetah-v4:
  <<: *paper
Walker2d-v4:
  <<: *paper
HopperNovel-v4:
  <<: *paper
HalfCheetahNovel-v4:
  <<: *paper
Walker2dNovel-v4:
  <<: *paper

# The budgets of hip3.yml's presets, so every method gets the same number of real steps and updates per step.
# (`sb3_hip3.benchmark` reads only learning_starts from here; its SAC takes the rest from hip3.yml's preset.)
mini:
  n_timesteps: 10000
  policy_kwargs: "dict(net_arch=[128, 128])"
  learning_starts: 1000
  gradient_steps: 5

midi:
  n_timesteps: 30000
  policy_kwargs: "dict(net_arch=[128, 128])"
  learning_starts: 1000
  gradient_steps: 5

smoke:
  n_timesteps: 300
  policy_kwargs: "dict(net_arch=[32, 32])"
  learning_starts: 100
  batch_size: 32
  buffer_size: 10000
