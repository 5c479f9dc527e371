"""MBPO (Janner et al., 2019): SAC on a mixture of real and short model-rollout data, the model learned online."""

from typing import Any, TypeVar

from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_hip3.dynamics.dyna import INITIAL_ROLLOUT_STATES, DynaCallback, MixedReplayBuffer
from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.termination import TerminationFn

SelfMBPO = TypeVar("SelfMBPO", bound="MBPO")

#: MBPO's rollout-length schedules (min_epoch, max_epoch, min_length, max_length) per env family.
MBPO_ROLLOUT_SCHEDULES = {"hopper": (20, 100, 1, 15), "halfcheetah": (20, 100, 1, 1), "walker2d": (20, 100, 1, 1)}


class MBPO(SAC):
    """
    Model-Based Policy Optimization as an SB3 ``SAC``: every ``model_train_freq`` real steps the ensemble is retrained on
    the real buffer and ``rollout_batch_size`` short model rollouts (length k, optionally MBPO's linear schedule) refill
    the model buffer; each SAC batch takes ``real_ratio`` of its transitions from the real buffer, the rest from the
    model buffer. The Dyna loop is :class:`~sb3_hip3.dynamics.dyna.DynaCallback`, added to every ``learn`` call.

    The ensemble's weights, optimizer and normalizer are saved inside the SB3 zip (as torch state dicts), so
    ``MBPO.load`` restores the model with the policy.

    :param env_id: gymnasium id (or family) whose termination function the model rollouts use; default: the env's.
    :param termination_fn: an explicit termination function instead (for envs outside the known families); it is
        not saved with the model: pass it again to ``MBPO.load(path, env, termination_fn=fn)``.
    :param ensemble: a (possibly pre-trained) world model; default: a new one with ``ensemble_kwargs``.
    :param model_train_freq: real steps between model updates (MBPO: 250).
    :param rollout_length: k when ``rollout_schedule`` is None.
    :param rollout_schedule: MBPO's ``(min_epoch, max_epoch, min_length, max_length)``.
    :param rollout_batch_size: model rollouts per update (MBPO: 100,000).
    :param model_retain_epochs: epochs of model rollouts the model buffer keeps.
    :param real_ratio: share of real transitions per batch (MBPO: 0.05).
    :param model_fit_kwargs: keyword arguments of each :meth:`ProbabilisticEnsemble.fit`.
    :param initial_rollout_states: fill the model buffer once the real buffer holds this many states instead of after
        the first model update (only meaningful for a pre-trained ``ensemble``; :meth:`from_offline` sets
        ``INITIAL_ROLLOUT_STATES``).
    The remaining parameters are SAC's; MBPO's own defaults are ``gradient_steps=20`` and ``learning_starts=5000``.
    """

    def __init__(
        self,
        policy: str | type,
        env: GymEnv | str,
        env_id: str | None = None,
        termination_fn: TerminationFn | None = None,
        ensemble: ProbabilisticEnsemble | None = None,
        ensemble_kwargs: dict[str, Any] | None = None,
        model_train_freq: int = 250,
        rollout_length: int = 1,
        rollout_schedule: tuple[int, int, int, int] | None = None,
        rollout_batch_size: int = 100_000,
        model_retain_epochs: int = 1,
        real_ratio: float = 0.05,
        model_fit_kwargs: dict[str, Any] | None = None,
        initial_rollout_states: int | None = None,
        gradient_steps: int = 20,
        learning_starts: int = 5000,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        replay_buffer_kwargs = {"real_ratio": real_ratio, **(replay_buffer_kwargs or {})}
        super().__init__(
            policy,
            env,
            gradient_steps=gradient_steps,
            learning_starts=learning_starts,
            replay_buffer_class=MixedReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            _init_setup_model=False,
            **kwargs,
        )
        self.env_id = env_id
        self.termination_fn = termination_fn
        # A given ensemble defines the architecture that load() must rebuild before restoring the weights.
        self.ensemble_kwargs = ensemble._constructor_kwargs() if ensemble is not None else dict(ensemble_kwargs or {})
        self.model_train_freq = model_train_freq
        self.rollout_length = rollout_length
        self.rollout_schedule = rollout_schedule
        self.rollout_batch_size = rollout_batch_size
        self.model_retain_epochs = model_retain_epochs
        self.real_ratio = real_ratio
        # MBPO refits its input normalizer on the whole real buffer at every model update.
        self.model_fit_kwargs = {"refit_normalizer": True, **(model_fit_kwargs or {})}
        self.initial_rollout_states = initial_rollout_states
        self.ensemble = ensemble
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.env_id is None and isinstance(self.env, DummyVecEnv) and self.env.envs[0].spec is not None:
            self.env_id = self.env.envs[0].spec.id
        if self.env_id is None and self.termination_fn is None:
            raise ValueError("MBPO needs env_id or termination_fn (for the model rollouts) when the env carries no spec")
        if self.ensemble is None:
            if not (isinstance(self.observation_space, spaces.Box) and isinstance(self.action_space, spaces.Box)):
                raise ValueError("MBPO needs Box observation and action spaces")
            kwargs = {"seed": self.seed, "device": self.device, **self.ensemble_kwargs}
            self.ensemble = ProbabilisticEnsemble(self.observation_space, self.action_space, **kwargs)

    def _dyna_callback(self) -> DynaCallback:
        assert self.ensemble is not None
        return DynaCallback(
            self.ensemble,
            None if self.termination_fn is not None else self.env_id,
            termination_fn=self.termination_fn,
            model_train_freq=self.model_train_freq,
            rollout_length=self.rollout_length,
            rollout_schedule=self.rollout_schedule,
            rollout_batch_size=self.rollout_batch_size,
            model_retain_epochs=self.model_retain_epochs,
            fit_kwargs=self.model_fit_kwargs,
            initial_rollout_states=self.initial_rollout_states,
            seed=self.seed,
        )

    def learn(
        self: SelfMBPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MBPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMBPO:
        """SAC's ``learn`` with the Dyna callback in front of ``callback``."""
        callbacks: list[BaseCallback] = [self._dyna_callback()]
        if isinstance(callback, list):
            callbacks += callback
        elif isinstance(callback, BaseCallback):
            callbacks.append(callback)
        return super().learn(
            total_timesteps,
            callback=CallbackList(callbacks),
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    @classmethod
    def from_offline(cls, offline_model: SAC, env: GymEnv, ensemble: ProbabilisticEnsemble, **kwargs: Any) -> "MBPO":
        """
        MBPO fine-tuning that starts from an offline-trained SAC (e.g. MOPO) and its world model (MOPO + MBPO).

        The actor, critics and temperature are copied from ``offline_model``; the ensemble keeps training online. By
        default the model buffer is filled once 250 real states are in (the model is already fitted) and the online
        refits keep the ensemble's offline input normalizer, in whose space its weights were trained.
        """
        kwargs.setdefault("policy_kwargs", offline_model.policy_kwargs)
        kwargs.setdefault("initial_rollout_states", INITIAL_ROLLOUT_STATES)
        kwargs["model_fit_kwargs"] = {"refit_normalizer": False, **(kwargs.get("model_fit_kwargs") or {})}
        model = cls(type(offline_model.policy), env, ensemble=ensemble, **kwargs)
        model.policy.load_state_dict(offline_model.policy.state_dict())
        if offline_model.log_ent_coef is not None and model.log_ent_coef is not None:
            model.log_ent_coef.data.copy_(offline_model.log_ent_coef.data)
        return model

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        # Whether the ensemble's input normalizer is fitted decides whether its next fit re-standardizes the inputs
        # (its weights would then see another input space): kept next to the weights.
        assert self.ensemble is not None
        self.ensemble_normalizer_fitted = self.ensemble.normalizer_fitted
        super().save(path, exclude=exclude, include=include)

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: Any = "auto") -> None:
        super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        if self.ensemble is not None and hasattr(self, "ensemble_normalizer_fitted"):
            self.ensemble.normalizer_fitted = bool(self.ensemble_normalizer_fitted)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        ensemble_variables = ["ensemble.input_mean", "ensemble.input_std", "ensemble.elites"]
        return [*state_dicts, "ensemble.network", "ensemble.optimizer"], [*variables, *ensemble_variables]

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "ensemble", "termination_fn"]
