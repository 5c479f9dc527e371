"""
Fitted Q Evaluation (Le et al., 2019): an off-policy estimate of a policy's value from the offline dataset alone.

HiP3 can rank its pool with it instead of real rollouts (``topk_method="fqe"``, the paper's Table 10): no real step
is spent, at the price of one small Q-network trained per policy.
"""

import copy
import itertools

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import PolicyPredictor
from torch import nn
from torch.nn import functional as F

from sb3_hip3.data import OfflineDataset


def episode_start_states(dataset: OfflineDataset) -> np.ndarray:
    """The first observation of every episode of the dataset, shape (n_episodes, obs_dim)."""
    ends = np.flatnonzero(dataset.terminals | dataset.timeouts)
    starts = np.concatenate([[0], ends[:-1] + 1]) if len(ends) else np.array([0])
    return dataset.observations[starts[starts < len(dataset)]]


def fitted_q_evaluation(
    policy: PolicyPredictor,
    dataset: OfflineDataset,
    gamma: float = 0.99,
    n_steps: int = 2000,
    batch_size: int = 256,
    hidden_sizes: tuple[int, ...] = (256, 256),
    learning_rate: float = 3e-4,
    tau: float = 0.005,
    seed: int | None = None,
) -> float:
    """
    Estimate the discounted return of ``policy``'s deterministic actions from the episode starts of ``dataset``.

    A Q-network regresses on ``r + gamma (1 - terminal) Q_target(s', pi(s'))`` over batches of the dataset (a Polyak-
    averaged target network, Adam), then the estimate is ``mean_s0 Q(s0, pi(s0))``.

    :param policy: anything with SB3's ``predict`` (an SB3 model).
    :param dataset: the offline data (never the online env).
    :param gamma: discount.
    :param n_steps: gradient steps.
    :param batch_size: transitions per step.
    :param hidden_sizes: the Q-network's hidden layers.
    :param learning_rate: Adam's learning rate.
    :param tau: Polyak coefficient of the target network.
    :param seed: seed of the network and the batches.
    :return: the value estimate, in the dataset's reward units.
    """
    rng = np.random.default_rng(seed)
    sizes = [dataset.obs_dim + dataset.action_dim, *hidden_sizes]
    with th.random.fork_rng(devices=[]):
        th.manual_seed(int(rng.integers(2**31)))
        layers: list[nn.Module] = []
        for d_in, d_out in itertools.pairwise(sizes):
            layers += [nn.Linear(d_in, d_out), nn.ReLU()]
        q_network = nn.Sequential(*layers, nn.Linear(sizes[-1], 1))
    q_target = copy.deepcopy(q_network).requires_grad_(False)
    optimizer = th.optim.Adam(q_network.parameters(), lr=learning_rate)

    # The policy's actions at every next state are fixed: compute them once.
    next_actions = policy.predict(dataset.next_observations, deterministic=True)[0].astype(np.float32)
    tensors = [
        th.as_tensor(array)
        for array in (
            dataset.observations,
            dataset.actions,
            dataset.rewards[:, None],
            dataset.next_observations,
            next_actions,
            dataset.terminals[:, None].astype(np.float32),
        )
    ]
    for _ in range(n_steps):
        idx = th.as_tensor(rng.integers(len(dataset), size=batch_size))
        obs, actions, rewards, next_obs, next_act, terminals = (tensor[idx] for tensor in tensors)
        with th.no_grad():
            target = rewards + gamma * (1.0 - terminals) * q_target(th.cat([next_obs, next_act], dim=1))
        loss = F.mse_loss(q_network(th.cat([obs, actions], dim=1)), target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        with th.no_grad():
            for parameter, target_parameter in zip(q_network.parameters(), q_target.parameters()):
                target_parameter.mul_(1.0 - tau).add_(tau * parameter)

    starts = episode_start_states(dataset)
    start_actions = policy.predict(starts, deterministic=True)[0].astype(np.float32)
    with th.no_grad():
        values = q_network(th.cat([th.as_tensor(starts), th.as_tensor(start_actions)], dim=1))
    return float(values.mean())
