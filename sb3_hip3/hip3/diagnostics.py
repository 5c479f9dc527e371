"""
What a pool looks like at the switch: each policy's model-rollout objectives, its real return, and whether its
offline critic knows that return before the first online update.
"""

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC

from sb3_hip3.common.pareto import non_dominated_mask
from sb3_hip3.hip3.pool import ParetoPool
from sb3_hip3.mosaic import MOSAIC

#: Columns of :func:`pool_table`'s rows.
POOL_COLUMNS = (
    "policy", "v1", "v2", "J_r", "J_u", "real_return", "discounted_return", "q_r_s0", "on_front",
)  # fmt: skip


def critic_at_start(model: SAC, env: gym.Env, n_episodes: int, gamma: float, seed: int | None) -> dict[str, float]:
    """
    The policy's real returns and its ``Q_r`` critic's value of the first state, over seeded deterministic episodes.

    ``q_r_s0`` is ``min_i Q_r,i(s0, pi(s0))`` (the twin minimum SAC's targets use) and ``discounted_return`` the
    real ``sum_t gamma^t r_t`` it estimates: a critic that is right at the switch has the two close.

    :param model: an SB3 SAC-family model (a pool policy).
    :param env: the real task.
    :param n_episodes: episodes, seeded ``seed, seed + 1, ...``.
    :param gamma: the discount of the critic.
    :param seed: first episode seed.
    :return: means over episodes of ``real_return`` (undiscounted), ``discounted_return`` and ``q_r_s0``.
    """
    returns, discounted, values = [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=None if seed is None else seed + episode)
        with th.no_grad():
            obs_tensor, _ = model.policy.obs_to_tensor(obs)
            action = model.actor(obs_tensor, deterministic=True)
            values.append(float(th.min(th.cat(model.critic(obs_tensor, action), dim=1)).item()))
        total, discounted_total, discount, done = 0.0, 0.0, 1.0, False
        while not done:
            action_np, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action_np)
            total += float(reward)
            discounted_total += discount * float(reward)
            discount *= gamma
            done = terminated or truncated
        returns.append(total)
        discounted.append(discounted_total)
    return {
        "real_return": float(np.mean(returns)),
        "discounted_return": float(np.mean(discounted)),
        "q_r_s0": float(np.mean(values)),
    }


def pool_table(
    pool: ParetoPool, env_id: str, n_episodes: int = 5, seed: int | None = 0, algorithm: type[SAC] = MOSAIC
) -> list[dict[str, Any]]:
    """
    One row per pool policy (:data:`POOL_COLUMNS`): its reference vector, its ``(J_r, J_u)`` by model rollouts (the
    pool's own objectives), its real same-task returns and its critic's ``Q_r(s0)`` (:func:`critic_at_start`), and
    whether it is on the pool's non-dominated front.

    :param pool: a HiP3 pool.
    :param env_id: the task the data came from.
    :param n_episodes: real episodes per policy.
    :param seed: seed of the first episode (the same episodes for every policy).
    :param algorithm: the SB3 class of the pool's policies (``HiP3.pool_algorithm``).
    """
    on_front = non_dominated_mask(pool.objectives)
    env = gym.make(env_id)
    rows = []
    for entry, front in zip(pool, on_front):
        model = entry.load_model("cpu", algorithm)
        assert isinstance(model, SAC)
        real = critic_at_start(model, env, n_episodes, float(model.gamma), seed)
        rows.append(
            {
                "policy": entry.name,
                "v1": float(entry.reference_vector[0]),
                "v2": float(entry.reference_vector[1]),
                "J_r": float(entry.objectives[0]),
                "J_u": float(entry.objectives[1]),
                **real,
                "on_front": bool(front),
            }
        )
    env.close()
    return rows
