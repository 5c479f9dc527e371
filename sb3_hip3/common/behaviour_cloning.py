"""
Behaviour cloning of an SB3 SAC actor on a dataset's (state, action) pairs: a way to initialize a pool policy.

Algorithm 1 line 6 ("Initialize a policy") leaves the initialization open; P3, HiP3's predecessor, starts each
policy from behaviour cloning, so that MOSAIC's first updates start inside the data's support rather than from
SB3's near-uniform initial policy.
"""

import numpy as np
import torch as th
from stable_baselines3.sac.policies import Actor


def behaviour_clone(
    actor: Actor,
    observations: np.ndarray,
    actions: np.ndarray,
    n_steps: int,
    batch_size: int = 256,
    learning_rate: float = 3e-4,
    seed: int | None = None,
) -> tuple[float, float]:
    """
    Fit ``actor``'s mean action ``tanh(mu(s))`` to the dataset's actions by least squares, in place.

    Least squares on the mean, not maximum likelihood of the squashed Gaussian: on Hopper medium-replay the mean action
    fits better this way (held-out squared error 0.173 vs 0.191 after 10,000 steps, 0.166 vs 0.182 after 20,000;
    ``benchmarks/results/behaviour_cloning.md``) at about 3/4 of the time per step, and the likelihood's optimum
    depends on how far the data's saturated actions are pulled inside the box, where its tanh Jacobian is unbounded.
    The spread stays where SB3 initializes it, for SAC's temperature to tune. Its own Adam optimizer, not the
    actor's: the RL optimizer that follows starts with clear moments.

    :param actor: an SB3 SAC actor (a MOSAIC policy's too).
    :param observations: (N, obs_dim) states in the env's units.
    :param actions: (N, action_dim) the dataset's actions already in the actor's [-1, 1] box (SB3's
        ``policy.scale_action``).
    :param n_steps: gradient steps, each on ``batch_size`` rows drawn uniformly with replacement.
    :param learning_rate: Adam's step size.
    :param seed: seed of the minibatch draws.
    :return: the mean squared error per action component of the first and the last minibatch (the box's units).
    """
    if len(observations) != len(actions):
        raise ValueError(f"{len(observations)} observations but {len(actions)} actions")
    if n_steps <= 0:
        raise ValueError(f"n_steps must be positive, got {n_steps}")
    rng = np.random.default_rng(seed)
    device = actor.device
    states = th.as_tensor(observations, dtype=th.float32, device=device)
    targets = th.as_tensor(np.clip(actions, -1.0, 1.0), dtype=th.float32, device=device)
    optimizer = th.optim.Adam(actor.parameters(), lr=learning_rate)
    actor.set_training_mode(True)
    losses = []
    for step in range(n_steps):
        rows = th.as_tensor(rng.integers(len(states), size=batch_size), device=device)
        mean_actions, _, _ = actor.get_action_dist_params(states[rows])
        loss = th.nn.functional.mse_loss(th.tanh(mean_actions), targets[rows])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step in (0, n_steps - 1):
            losses.append(float(loss.item()))
    actor.set_training_mode(False)
    return losses[0], losses[-1]
