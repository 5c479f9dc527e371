"""Policy evaluation inside the learned model: the (J_r, J_u) of a policy measured by model rollouts."""

import numpy as np
from stable_baselines3.common.type_aliases import PolicyPredictor

from sb3_hip3.dynamics.model_env import ModelEnvVecEnv


def model_rollout_objectives(
    policy: PolicyPredictor,
    model_env: ModelEnvVecEnv,
    kappa: float = 1.5,
    gamma: float = 1.0,
    deterministic: bool = True,
) -> np.ndarray:
    """
    Mean returns of r_hat and of ``u_hat = exp(-u / kappa)`` over one episode of each of the env's sub-envs.

    Each sub-env runs from a fresh start state until it terminates or reaches ``model_env.horizon``; after its
    episode ends, the steps of its auto-reset continuation are not counted. The env is reset first.

    :param policy: anything with SB3's ``predict(obs, deterministic)`` (an SB3 model or policy).
    :param model_env: the model env to roll out in; its ``n_envs`` is the number of episodes and its ``horizon``
        their length.
    :param kappa: temperature of u_hat.
    :param gamma: discount of the returns (1.0: undiscounted sums over the horizon).
    :param deterministic: act with the policy's deterministic action.
    :return: ``(J_r, J_u)`` of shape (2,), float64: the mean over episodes of the (discounted) sums.
    """
    obs = np.asarray(model_env.reset())
    alive = np.ones(model_env.num_envs, dtype=bool)
    returns = np.zeros((model_env.num_envs, 2))
    discount = 1.0
    for _ in range(model_env.horizon):
        actions, _ = policy.predict(obs, deterministic=deterministic)
        next_obs, rewards, dones, infos = model_env.step(actions)
        obs = np.asarray(next_obs)
        utilities = np.exp(-np.array([info["uncertainty"] for info in infos]) / kappa)
        returns[alive, 0] += discount * rewards[alive]
        returns[alive, 1] += discount * utilities[alive]
        alive &= ~dones
        discount *= gamma
        if not alive.any():
            break
    return returns.mean(axis=0)
