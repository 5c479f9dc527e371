"""
The Dyna engine shared by MBPO, MOPO+MBPO and HiP3's online stage.

Every ``model_train_freq`` real steps the ensemble is retrained on the real buffer D_E, then ``rollout_batch_size``
model rollouts of ``rollout_length`` steps, started from states of D_E, fill the model buffer D_M. The learner samples
its batches from D_E and D_M mixed (``real_ratio`` of each batch from D_E, MBPO's recipe). What differs between the
methods is only which policy acts in the rollouts (``action_fn``), which reward they carry (``reward_fn`` of the
model env) and whether the model is retrained at all.
"""

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecNormalize

from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.model_env import ModelEnvVecEnv, RewardFn
from sb3_hip3.dynamics.termination import TerminationFn

#: ``action_fn(observations (n, obs_dim)) -> actions (n, action_dim)``: who acts in the model rollouts.
ActionFn = Callable[[np.ndarray], np.ndarray]


#: Real states after which a Dyna loop with an offline-fitted model makes its first rollouts (``initial_rollout_states``).
INITIAL_ROLLOUT_STATES = 250
#: D_E's size below which the model is neither refit nor rolled out: its fit holds out part of the transitions.
MIN_REAL_TRANSITIONS = 2
#: Real steps per epoch, the unit of MBPO's rollout schedule and of D_M's retention (MBPO's 1000).
EPOCH_LENGTH = 1000


def concatenate_samples(first: ReplayBufferSamples, second: ReplayBufferSamples) -> ReplayBufferSamples:
    """One batch of ``first``'s rows then ``second``'s (each field concatenated along the batch axis)."""
    return ReplayBufferSamples(*(th.cat([a, b]) for a, b in zip(first[:5], second[:5])))


class ModelReplayBuffer:
    """
    D_M: a ring buffer of model transitions, filled in large batches and sampled as SB3 ``ReplayBufferSamples``.

    Only the newest ``retained`` transitions are sampled (default: all of ``capacity``): MBPO sizes its model pool
    from the *current* rollout length, so a Dyna loop whose length grows allocates for the largest one and narrows
    the window while rollouts are short.

    :param capacity: transitions stored; the oldest are overwritten.
    :param obs_dim: observation size.
    :param action_dim: action size.
    :param device: where sampled tensors go.
    :param seed: seed of the sampling.
    """

    def __init__(
        self, capacity: int, obs_dim: int, action_dim: int, device: th.device | str = "auto", seed: int | None = None
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self.capacity = capacity
        self.device = get_device(device)
        self.observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, action_dim), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)
        self.pos = 0
        self.full = False
        self.retained = capacity
        self.rng = np.random.default_rng(seed)

    def size(self) -> int:
        """Transitions that can be sampled: the newest ``retained`` of those stored."""
        return min(self.capacity if self.full else self.pos, self.retained)

    def add_batch(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        dones: np.ndarray,
    ) -> None:
        """Append n transitions (arrays with a leading dimension n); ``dones`` are true terminations only."""
        n = len(observations)
        if n > self.capacity:
            keep = slice(n - self.capacity, n)
            observations, actions, rewards = observations[keep], actions[keep], rewards[keep]
            next_observations, dones, n = next_observations[keep], dones[keep], self.capacity
        indices = (self.pos + np.arange(n)) % self.capacity
        self.observations[indices] = observations
        self.actions[indices] = actions
        self.rewards[indices] = rewards
        self.next_observations[indices] = next_observations
        self.dones[indices] = dones
        self.full = self.full or self.pos + n >= self.capacity
        self.pos = int((self.pos + n) % self.capacity)

    def sample(self, batch_size: int) -> ReplayBufferSamples:
        # Counted back from the newest entry, so the window holds the most recent rollouts.
        indices = (self.pos - 1 - self.rng.integers(self.size(), size=batch_size)) % self.capacity
        to_torch = lambda array: th.as_tensor(array, device=self.device)  # noqa: E731
        return ReplayBufferSamples(
            to_torch(self.observations[indices]),
            to_torch(self.actions[indices]),
            to_torch(self.next_observations[indices]),
            to_torch(self.dones[indices, None]),
            to_torch(self.rewards[indices, None]),
        )


class MixedReplayBuffer(ReplayBuffer):
    """
    SB3 ``ReplayBuffer`` holding the real transitions D_E, whose ``sample`` mixes in model transitions from D_M.

    Pass it as ``replay_buffer_class`` to SAC (with ``replay_buffer_kwargs=dict(real_ratio=...)``); the Dyna callback
    attaches D_M. Until D_M holds data, batches are all real.

    :param real_ratio: fraction of each batch drawn from D_E (MBPO uses 0.05).
    Other parameters are ``ReplayBuffer``'s.

    ``reward_bonus``, when set, is added to every sampled reward: a callable of the batch's observations (batch,
    obs_dim) and stored (policy-scaled) actions (batch, action_dim) returning (batch, 1), evaluated at sampling time so
    that it can follow a model that is retrained meanwhile (HiP3's arms add their weighted ``u_hat``).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        real_ratio: float = 0.05,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("MixedReplayBuffer does not support optimize_memory_usage=True")
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.real_ratio = real_ratio
        self.model_buffer: ModelReplayBuffer | None = None
        self.reward_bonus: Callable[[th.Tensor, th.Tensor], th.Tensor] | None = None

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        samples = self._sample_mixed(batch_size, env)
        if self.reward_bonus is None:
            return samples
        return samples._replace(rewards=samples.rewards + self.reward_bonus(samples.observations, samples.actions))

    def _sample_mixed(self, batch_size: int, env: VecNormalize | None) -> ReplayBufferSamples:
        if self.model_buffer is None or self.model_buffer.size() == 0:
            return super().sample(batch_size, env=env)
        n_real = round(batch_size * self.real_ratio)
        model = self.model_buffer.sample(batch_size - n_real)
        if n_real == 0:
            return model
        real = super().sample(n_real, env=env)
        return concatenate_samples(real, model)

    def transitions(self) -> dict[str, np.ndarray]:
        """The stored real transitions as flat arrays (what the ensemble is retrained on)."""
        end = self.buffer_size if self.full else self.pos
        flat = lambda array: array[:end].reshape(end * self.n_envs, *array.shape[2:])  # noqa: E731
        return {
            "observations": flat(self.observations),
            "actions": flat(self.actions),
            "rewards": flat(self.rewards),
            "next_observations": flat(self.next_observations),
        }

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` stored observations drawn uniformly: the start states of the model rollouts."""
        end = self.buffer_size if self.full else self.pos
        return self.observations[rng.integers(end, size=n), rng.integers(self.n_envs, size=n)]


class DatasetMixedReplayBuffer(ReplayBuffer):
    """
    SB3 ``ReplayBuffer`` of an offline learner's model rollouts whose ``sample`` takes ``real_ratio`` of each batch
    from a fixed store of dataset transitions (MOPO's recipe: 5 % real data in every batch).

    The real rows bring the data's true rewards and terminations into every batch, which short truncated model
    rollouts lack (measured on mini Hopper random, they do not keep MOPO's critic from diverging:
    ``benchmarks/results/mopo_offline.md``). Until :meth:`set_dataset` is called (it is not saved: SB3 keeps replay
    buffers out of its zips), sampling refuses rather than silently dropping the real share; so does a
    ``VecNormalize`` env, whose statistics the stored dataset rows would miss.

    :param real_ratio: fraction of each batch drawn from the dataset, in [0, 1].
    Other parameters are ``ReplayBuffer``'s.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        real_ratio: float = 0.05,
    ) -> None:
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.real_ratio = real_ratio
        self.dataset: ModelReplayBuffer | None = None

    def set_dataset(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminals: np.ndarray,
        seed: int | None = None,
    ) -> None:
        """
        The real transitions, arrays with a leading dimension N; ``actions`` as the buffer stores them (the policy's
        [-1, 1] scale) and ``terminals`` true terminations only (a time limit bootstraps).
        """
        store = ModelReplayBuffer(len(observations), observations.shape[1], actions.shape[1], self.device, seed=seed)
        store.add_batch(observations, actions, rewards, next_observations, terminals.astype(np.float32))
        self.dataset = store

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        n_real = round(batch_size * self.real_ratio)
        if n_real == 0:
            return super().sample(batch_size, env=env)
        if self.dataset is None:
            raise RuntimeError(f"real_ratio={self.real_ratio} needs the dataset's transitions: call set_dataset first")
        if env is not None:
            raise ValueError("DatasetMixedReplayBuffer does not normalize its dataset rows: learn without VecNormalize")
        real = self.dataset.sample(n_real)
        if n_real == batch_size:
            return real
        model = super().sample(batch_size - n_real, env=env)
        return concatenate_samples(real, model)


class DynaCallback(BaseCallback):
    """
    The Dyna loop as an SB3 callback for an off-policy learner whose replay buffer is a :class:`MixedReplayBuffer`.

    Every ``model_train_freq`` calls (real steps) it retrains the ensemble on D_E and
    runs ``rollout_batch_size`` model rollouts of ``rollout_length`` steps from D_E's states into D_M. A rollout that
    terminates early restarts from a fresh D_E state for the remaining steps (the model env auto-resets), so every
    step adds a full batch; MBPO instead drops terminated rollouts, which gives fewer, longer-horizon transitions.

    :param ensemble: the world model (fitted offline, or fitted here from the first real data).
    :param env_id: gymnasium id (or family) whose termination function the model env uses.
    :param termination_fn: an explicit termination function instead (for envs outside the known families).
    :param model_train_freq: S_M, real steps between model updates and rollouts.
    :param rollout_length: k, steps per model rollout (its largest value when ``rollout_schedule`` is given).
    :param rollout_schedule: MBPO's ``(min_epoch, max_epoch, min_length, max_length)``: k grows linearly from
        ``min_length`` to ``max_length`` between those epochs (of :data:`EPOCH_LENGTH` real steps); ``None`` keeps k fixed.
    :param rollout_batch_size: rollouts per update (the model env's n_envs).
    :param model_retain_epochs: D_M keeps the rollouts of this many epochs of :data:`EPOCH_LENGTH` real steps.
    :param action_fn: who acts in the rollouts; ``None`` = the learner's own stochastic policy.
    :param reward_fn: the model env's reward (``None``: r_hat; MOPO passes ``r_hat - lambda u``).
    :param fit_kwargs: keyword arguments of :meth:`ProbabilisticEnsemble.fit` for the retraining (e.g. ``max_epochs``).
    :param initial_rollout_states: fill D_M, without retraining, as soon as D_E holds this many states instead of
        waiting ``model_train_freq`` steps with all-real batches (whichever comes first); for a model already fitted
        offline (HiP3, MOPO + MBPO). ``None`` (MBPO from scratch): the first rollouts follow the first model update.
    :param seed: seed of the model rollouts.
    """

    def __init__(
        self,
        ensemble: ProbabilisticEnsemble,
        env_id: str | None,
        termination_fn: TerminationFn | None = None,
        model_train_freq: int = 250,
        rollout_length: int = 1,
        rollout_batch_size: int = 50_000,
        rollout_schedule: tuple[int, int, int, int] | None = None,
        model_retain_epochs: int = 5,
        action_fn: ActionFn | None = None,
        reward_fn: RewardFn | None = None,
        fit_kwargs: dict[str, Any] | None = None,
        initial_rollout_states: int | None = None,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.ensemble = ensemble
        self.env_id = env_id
        self.termination_fn = termination_fn
        self.model_train_freq = model_train_freq
        if rollout_schedule is not None:
            rollout_length = max(rollout_schedule[2], rollout_schedule[3])
        self.rollout_length = rollout_length
        self.rollout_batch_size = rollout_batch_size
        self.rollout_schedule = rollout_schedule
        self.action_fn = action_fn
        self.reward_fn = reward_fn
        self.fit_kwargs = dict(fit_kwargs or {})
        self.initial_rollout_states = initial_rollout_states
        self.seed = seed
        self.model_retain_epochs = model_retain_epochs
        self.model_buffer_capacity = self.retained_transitions(rollout_length)
        self.model_buffer: ModelReplayBuffer | None = None
        self.model_env: ModelEnvVecEnv | None = None
        self.n_model_updates = 0

    @property
    def real_buffer(self) -> MixedReplayBuffer:
        """D_E: the learner's replay buffer."""
        buffer = getattr(self.model, "replay_buffer", None)
        assert isinstance(buffer, MixedReplayBuffer)
        return buffer

    def _init_callback(self) -> None:
        buffer = getattr(self.model, "replay_buffer", None)
        if not isinstance(buffer, MixedReplayBuffer):
            raise TypeError(f"DynaCallback needs a learner whose replay buffer is a MixedReplayBuffer, got {type(buffer)}")
        self.model_buffer = ModelReplayBuffer(
            self.model_buffer_capacity, self.ensemble.obs_dim, self.ensemble.action_dim, self.model.device, self.seed
        )
        buffer.model_buffer = self.model_buffer
        self.model_env = ModelEnvVecEnv(
            self.ensemble,
            buffer.sample_states,
            env_id=self.env_id,
            termination_fn=self.termination_fn,
            horizon=self.rollout_length,
            n_envs=self.rollout_batch_size,
            reward_fn=self.reward_fn,
            seed=self.seed,
        )

    def retained_transitions(self, rollout_length: int) -> int:
        """D_M's size at rollout length k: ``model_retain_epochs`` epochs of rollouts (MBPO's pool size)."""
        rollouts_per_epoch = max(1, EPOCH_LENGTH // self.model_train_freq)
        return self.rollout_batch_size * rollout_length * self.model_retain_epochs * rollouts_per_epoch

    def current_rollout_length(self) -> int:
        """k at the current real step: MBPO's linear schedule over epochs, or the fixed ``rollout_length``."""
        if self.rollout_schedule is None:
            return self.rollout_length
        min_epoch, max_epoch, min_length, max_length = self.rollout_schedule
        epoch = self.num_timesteps / EPOCH_LENGTH
        fraction = np.clip((epoch - min_epoch) / max(max_epoch - min_epoch, 1), 0.0, 1.0)
        return int(np.rint(min_length + fraction * (max_length - min_length)))

    def _policy_actions(self, observations: np.ndarray) -> np.ndarray:
        actions, _ = self.model.predict(observations, deterministic=False)
        return actions

    def _on_training_start(self) -> None:
        self.initial_rollout()

    def initial_rollout(self) -> None:
        """With ``initial_rollout_states``: fill D_M from the offline model once D_E holds that many states."""
        assert self.model_buffer is not None
        if self.initial_rollout_states is None or self.model_buffer.size() > 0:
            return
        if self.real_buffer.size() >= max(self.initial_rollout_states, MIN_REAL_TRANSITIONS):
            self.rollout()

    def real_step(self, step: int) -> None:
        """
        The model's share of real step ``step`` (1-based): every ``model_train_freq`` steps, retrain the ensemble on
        D_E and refill D_M (HiP3 Alg. 1 lines 18-21); between them, the initial rollout as soon as it is due.
        """
        self.num_timesteps = step
        if self.real_buffer.size() < MIN_REAL_TRANSITIONS:
            return
        if step % self.model_train_freq != 0:
            self.initial_rollout()
            return
        metrics = self.ensemble.fit(self.real_buffer.transitions(), **self.fit_kwargs)
        for key in ("holdout_mse", "epochs"):
            self.logger.record(f"model/{key}", metrics[key])
        self.rollout()
        self.n_model_updates += 1
        self.logger.record("model/n_updates", self.n_model_updates)

    def _on_step(self) -> bool:
        self.real_step(self.num_timesteps)
        return True

    def rollout(self) -> None:
        """``rollout_batch_size`` model rollouts of ``rollout_length`` steps from D_E's states, appended to D_M."""
        assert self.model_env is not None and self.model_buffer is not None
        action_fn = self.action_fn or self._policy_actions
        rollout_length = self.current_rollout_length()
        self.model_env.horizon = rollout_length
        self.model_buffer.retained = self.retained_transitions(rollout_length)
        observations = np.asarray(self.model_env.reset())
        uncertainties = []
        for _ in range(rollout_length):
            # Finished rollouts come back already restarted from D_E, so every step is a full batch.
            next_observations, _, _, _ = self.model_env.step(action_fn(observations))
            step = self.model_env.last_transition
            assert step is not None
            self.model_buffer.add_batch(
                step.observations, step.actions, step.rewards, step.next_observations, step.terminated.astype(np.float32)
            )
            uncertainties.append(step.uncertainties.mean())
            observations = np.asarray(next_observations)
        self.logger.record("model/rollout_length", rollout_length)
        self.logger.record("model/rollout_uncertainty", float(np.mean(uncertainties)))
        self.logger.record("model/model_buffer_size", self.model_buffer.size())
