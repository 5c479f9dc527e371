"""Policy evaluation inside the learned model: the (J_r, J_u) of a policy, and its episodes, by model rollouts."""

import numpy as np
from stable_baselines3.common.type_aliases import PolicyPredictor

from sb3_hip3.dynamics.model_env import ModelEnvVecEnv


def model_rollout_episodes(
    policy: PolicyPredictor,
    model_env: ModelEnvVecEnv,
    kappa: float = 1.5,
    gamma: float = 1.0,
    deterministic: bool = True,
) -> np.ndarray:
    """
    Returns of r_hat and of ``u_hat = exp(-u / kappa)``, and the length, of one episode of each of the env's sub-envs.

    Each sub-env runs from a fresh start state until it terminates or reaches ``model_env.horizon``; after its
    episode ends, the steps of its auto-reset continuation are not counted. The env is reset first.

    :param policy: anything with SB3's ``predict(obs, deterministic)`` (an SB3 model or policy).
    :param model_env: the model env to roll out in; its ``n_envs`` is the number of episodes and its ``horizon``
        their length.
    :param kappa: temperature of u_hat.
    :param gamma: discount of the returns (1.0: undiscounted sums over the horizon).
    :param deterministic: act with the policy's deterministic action.
    :return: shape (n_envs, 3), float64: per episode the (discounted) sums of r_hat and u_hat, and its number of
        model steps (at most ``model_env.horizon``; fewer when the termination function ended it).
    """
    obs = np.asarray(model_env.reset())
    alive = np.ones(model_env.num_envs, dtype=bool)
    episodes = np.zeros((model_env.num_envs, 3))
    discount = 1.0
    for _ in range(model_env.horizon):
        actions, _ = policy.predict(obs, deterministic=deterministic)
        next_obs, rewards, dones, infos = model_env.step(actions)
        obs = np.asarray(next_obs)
        utilities = np.exp(-np.array([info["uncertainty"] for info in infos]) / kappa)
        episodes[alive, 0] += discount * rewards[alive]
        episodes[alive, 1] += discount * utilities[alive]
        episodes[alive, 2] += 1
        alive &= ~dones
        discount *= gamma
        if not alive.any():
            break
    return episodes


def model_rollout_objectives(
    policy: PolicyPredictor,
    model_env: ModelEnvVecEnv,
    kappa: float = 1.5,
    gamma: float = 1.0,
    deterministic: bool = True,
) -> np.ndarray:
    """
    Mean returns of r_hat and of ``u_hat = exp(-u / kappa)`` over one episode of each of the env's sub-envs
    (:func:`model_rollout_episodes`, which takes the same arguments).

    :return: ``(J_r, J_u)`` of shape (2,), float64: the mean over episodes of the (discounted) sums.
    """
    return model_rollout_episodes(policy, model_env, kappa, gamma, deterministic)[:, :2].mean(axis=0)
