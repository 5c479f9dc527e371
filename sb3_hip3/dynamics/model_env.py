"""
The learned world model as an SB3 ``VecEnv``: SB3's off-policy loop on it *is* the MBPO / MOPO model-rollout loop.
"""

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.termination import TerminationFn, get_termination_fn

#: ``sampler(n, rng) -> states`` of shape (n, obs_dim): a start-state source that can grow while rollouts run.
StartStateSampler = Callable[[int, np.random.Generator], np.ndarray]
#: ``reward_fn(obs, actions, next_obs, model_rewards, uncertainty) -> rewards`` (n,), e.g. MOPO's ``r - lambda u``.
RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class ModelTransition(NamedTuple):
    """The arrays of the last ``step`` for vectorized consumers (no info dicts): each (n_envs, ...)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    uncertainties: np.ndarray


class ModelEnvVecEnv(VecEnv):
    """
    ``n_envs`` model rollouts stepping through a :class:`ProbabilisticEnsemble`, as a Stable-Baselines3 ``VecEnv``.

    Each sub-env starts from a state drawn uniformly from ``start_states``, steps through a randomly chosen elite per
    transition (A.5), terminates by the env family's termination function, is truncated after ``horizon`` steps, and
    resets itself with a fresh start state, the way SB3's ``DummyVecEnv`` auto-resets: the returned observation of a
    finished sub-env is its new start state and ``info["terminal_observation"]`` holds the last predicted one, with
    ``info["TimeLimit.truncated"]`` telling a time limit from a real termination. Every info carries
    ``info["uncertainty"]``, the ensemble's ``u(s, a)`` (A.4), which MOSAIC turns into its second objective.
    The reward stays a scalar (the model's ``r_hat``, or ``reward_fn`` of it), so SB3's wrappers and loggers work.
    ``last_transition`` holds the arrays of the last step (next observations before the auto-reset included), which
    is how the Dyna engine reads 50,000 rollouts without going through 50,000 info dicts.

    A prediction that is not finite (a model that diverged) ends that sub-env as terminated with reward 0, the
    largest float32 as uncertainty and the previous observation as terminal observation, so no NaN ever reaches a
    replay buffer.

    :param ensemble: the fitted world model.
    :param start_states: array of shape (N, obs_dim) of states to start from, or a ``sampler(n, rng)`` callable
        returning (n, obs_dim) (the online stage samples a growing real-environment buffer this way).
    :param env_id: gymnasium id (or env family) whose termination function to use when ``termination_fn`` is None.
    :param termination_fn: ``fn(obs, actions, next_obs) -> terminated`` of shape (n,); ``None`` and no ``env_id``
        means sub-envs end only by ``horizon``.
    :param horizon: rollout length k: a sub-env is truncated after this many model steps.
    :param n_envs: number of parallel rollouts (the MBPO rollout batch size).
    :param reward_fn: optional reward replacing the model's, ``reward_fn(obs, actions, next_obs, r_hat, u) -> (n,)``.
    :param deterministic: step with the elites' mean prediction instead of sampling (evaluation).
    :param seed: seed for start states, elite choice and model noise.
    """

    render_mode = None

    def __init__(
        self,
        ensemble: ProbabilisticEnsemble,
        start_states: np.ndarray | StartStateSampler,
        env_id: str | None = None,
        termination_fn: TerminationFn | None = None,
        horizon: int = 1,
        n_envs: int = 50,
        reward_fn: RewardFn | None = None,
        deterministic: bool = False,
        seed: int | None = None,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}")
        if n_envs < 1:
            raise ValueError(f"n_envs must be at least 1, got {n_envs}")
        self.ensemble = ensemble
        self.env_id = env_id
        if termination_fn is None and env_id is not None:
            termination_fn = get_termination_fn(env_id)
        self.termination_fn = termination_fn
        self.horizon = horizon
        self.reward_fn = reward_fn
        self.deterministic = deterministic
        self.obs_dim = ensemble.obs_dim
        observation_space = spaces.Box(
            low=ensemble.observation_space.low.astype(np.float32),
            high=ensemble.observation_space.high.astype(np.float32),
            dtype=np.float32,
        )
        super().__init__(n_envs, observation_space, ensemble.action_space)
        self.action_space: spaces.Box
        self._start_states: np.ndarray | StartStateSampler
        self.set_start_states(start_states)
        self._rng = np.random.default_rng(seed)
        self._generator = th.Generator(device=ensemble.device)
        self._seed_generator()
        self._obs = np.zeros((n_envs, self.obs_dim), dtype=np.float32)
        self._steps = np.zeros(n_envs, dtype=np.int64)
        self._actions: np.ndarray | None = None
        self.last_transition: ModelTransition | None = None

    # ------------------------------------------------------------------ start states

    def set_start_states(self, start_states: np.ndarray | StartStateSampler) -> None:
        """
        Swap the start-state source; sub-envs already running keep their state, new episodes draw from the new one.

        :param start_states: array (N, obs_dim) or ``sampler(n, rng) -> (n, obs_dim)``.
        """
        if not callable(start_states):
            states = np.asarray(start_states, dtype=np.float32)
            if states.ndim != 2 or states.shape[1] != self.obs_dim or len(states) == 0:
                raise ValueError(f"start_states must have shape (N >= 1, {self.obs_dim}), got {states.shape}")
            if not np.isfinite(states).all():
                raise ValueError("start_states contain non-finite values")
            start_states = states
        self._start_states = start_states

    def _sample_start_states(self, n: int) -> np.ndarray:
        if callable(self._start_states):
            states = np.asarray(self._start_states(n, self._rng), dtype=np.float32)
            if states.shape != (n, self.obs_dim):
                raise ValueError(f"start-state sampler returned shape {states.shape}, expected {(n, self.obs_dim)}")
            return states
        return self._start_states[self._rng.integers(len(self._start_states), size=n)]

    # ------------------------------------------------------------------ VecEnv API

    def _seed_generator(self) -> None:
        self._generator.manual_seed(int(self._rng.integers(2**63)))

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Re-seed start-state sampling and model noise at once (one random stream serves all sub-envs)."""
        self._rng = np.random.default_rng(seed)
        self._seed_generator()
        return [seed for _ in range(self.num_envs)]

    def reset(self) -> VecEnvObs:
        self._obs = self._sample_start_states(self.num_envs)
        self._steps[:] = 0
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        obs, actions = self._pending_step()
        prediction = self.ensemble.predict(obs, actions, deterministic=self.deterministic, generator=self._generator)
        return self._finish_step(obs, actions, *prediction)

    def _pending_step(self) -> tuple[np.ndarray, np.ndarray]:
        """The step ``step_async`` asked for: the current observations and the actions, clipped to the action space."""
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        low, high = self.action_space.low, self.action_space.high
        actions = np.clip(np.asarray(self._actions, dtype=np.float32).reshape(self.num_envs, -1), low, high)
        self._actions = None
        return self._obs, actions

    def _finish_step(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, rewards: np.ndarray, uncertainty: np.ndarray
    ) -> VecEnvStepReturn:
        """The step's rewards, terminations, time limits and auto-resets from the ensemble's prediction."""
        if self.reward_fn is not None:
            rewards = np.asarray(self.reward_fn(obs, actions, next_obs, rewards, uncertainty), dtype=np.float32)

        diverged = ~(np.isfinite(next_obs).all(axis=1) & np.isfinite(rewards) & np.isfinite(uncertainty))
        if diverged.any():
            next_obs[diverged] = obs[diverged]
            rewards[diverged] = 0.0
            # Maximal uncertainty: u_hat = exp(-u / kappa) = 0, a diverged model earns no pessimism reward.
            uncertainty[diverged] = np.finfo(np.float32).max
        terminated = diverged.copy()
        if self.termination_fn is not None:
            terminated |= np.asarray(self.termination_fn(obs, actions, next_obs), dtype=bool)
        self._steps += 1
        truncated = (self._steps >= self.horizon) & ~terminated
        dones = terminated | truncated

        self.last_transition = ModelTransition(obs, actions, rewards, next_obs.copy(), terminated, truncated, uncertainty)
        infos: list[dict[str, Any]] = [{"uncertainty": u} for u in uncertainty.tolist()]
        self._obs = next_obs
        done_idx = np.flatnonzero(dones)
        if len(done_idx) > 0:
            for i, is_truncated in zip(done_idx.tolist(), truncated[done_idx].tolist()):
                infos[i]["terminal_observation"] = next_obs[i].copy()
                infos[i]["TimeLimit.truncated"] = is_truncated
            self._obs[done_idx] = self._sample_start_states(len(done_idx))
            self._steps[done_idx] = 0
        return self._obs.copy(), rewards.astype(np.float32, copy=False), dones, infos

    def close(self) -> None:
        """Nothing to release: the ensemble belongs to the caller."""

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Sub-envs are rows of one model, so every sub-env reports this VecEnv's attribute."""
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the shared model env (it cannot differ between sub-envs)."""
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **kwargs: Any) -> list[Any]:
        # One model serves every sub-env: call the method once and report its result for each index.
        result = getattr(self, method_name)(*method_args, **kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def step_model_envs(envs: Sequence[VecEnv], actions: Sequence[np.ndarray]) -> list[VecEnvStepReturn]:
    """
    Step several model envs of one ensemble at once: one pass of its network over all their rollouts.

    Each env draws its elites, model noise and new start states from its own random streams, as its own ``step``
    would, so its step is the one it would take alone (up to the rounding of the larger matrix products). Several
    learners rolling out in one model (HiP3's reference vectors trained in lockstep) pay for about one large batch
    instead of many small ones.

    :param envs: ``ModelEnvVecEnv``s, all stepping through the same :class:`ProbabilisticEnsemble` object, all
        stochastic or all deterministic.
    :param actions: per env, its actions (n_envs_i, action_dim).
    :return: per env, what its ``step(actions[i])`` returns: ``(obs, rewards, dones, infos)``.
    :raises TypeError: for an env that is not a ``ModelEnvVecEnv``.
    :raises ValueError: for envs of different ensembles or determinism, an env given twice, or not one action array
        per env.
    """
    if len(envs) != len(actions):
        raise ValueError(f"{len(actions)} action arrays for {len(envs)} envs")
    if not envs:
        return []
    model_envs = [env for env in envs if isinstance(env, ModelEnvVecEnv)]
    if len(model_envs) < len(envs):
        raise TypeError(f"step_model_envs steps ModelEnvVecEnvs, got {sorted({type(env).__name__ for env in envs})}")
    if len({id(env) for env in model_envs}) < len(model_envs):
        raise ValueError("step_model_envs got the same env twice: each env takes one step")
    if any(env.ensemble is not model_envs[0].ensemble for env in model_envs):
        raise ValueError("step_model_envs steps envs of one ensemble object; these envs hold different ones")
    if len({env.deterministic for env in model_envs}) > 1:
        raise ValueError("step_model_envs steps envs that are all stochastic or all deterministic")
    pending = []
    for env, env_actions in zip(model_envs, actions):
        env.step_async(env_actions)
        pending.append(env._pending_step())
    predictions = model_envs[0].ensemble.predict_together(
        [(obs, env_actions, env._generator) for env, (obs, env_actions) in zip(model_envs, pending)],
        model_envs[0].deterministic,
    )
    return [env._finish_step(*step, *prediction) for env, step, prediction in zip(model_envs, pending, predictions)]


@dataclass(frozen=True)
class UncertaintyPenalty:
    """MOPO's reward ``r_hat - lambda u`` as a :class:`ModelEnvVecEnv` ``reward_fn`` (a class, so it pickles)."""

    #: lambda, reward units per unit of u.
    penalty_coef: float

    def __call__(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, rewards: np.ndarray, uncertainty: np.ndarray
    ) -> np.ndarray:
        return rewards - self.penalty_coef * uncertainty
