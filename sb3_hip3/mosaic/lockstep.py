"""
Several MOSAIC learners trained in lockstep: one batched network for all their actors, one for all their critics.

Each learner stays a :class:`~sb3_hip3.mosaic.MOSAIC` with its own env, replay buffer, reference vector, stage,
temperature, objective scale, logger and optimizer state: SB3 collects its rollouts and saves it as always. The
gradient step is shared: the learners' weights live, while they train, stacked on a leading learner axis, and one
forward and backward pass updates them all. Given ``step_envs``, so are the rollouts' action sampling and env step.
The fixed cost of an update (Python, autograd and optimizer calls, small model passes) is paid once for n learners
and the products run as batched matrix products; the products themselves cost what they cost: HiP3's pool of 5
vectors on this project's 2-core machines takes 0.70x the per-vector pool's time on one core at 128 units, 0.86x on
two (two lockstep groups against two per-vector processes), and 0.96-1.00x at 256 units
(``benchmarks/results/pool.md``).
"""

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN
from torch import nn

from sb3_hip3.mosaic.buffers import MultiObjectiveReplayBufferSamples
from sb3_hip3.mosaic.mosaic import ASCENT, CORRECTION, MOSAIC, ascent_weights, correction_weights, polyak_update

#: SB3's ``SquashedDiagGaussianDistribution`` epsilon in ``log(1 - tanh(x)^2 + eps)``.
SQUASH_EPSILON = 1e-6

#: ``step_envs(envs, actions) -> [env.step(actions[i]) for each env]``, computed together (for the learners' envs of
#: one world model, :func:`sb3_hip3.dynamics.model_env.step_model_envs`).
JointStep = Callable[[Sequence[VecEnv], Sequence[np.ndarray]], list[VecEnvStepReturn]]


class _SteppedVecEnv(VecEnvWrapper):
    """A learner's env for one step already taken: ``step(action)`` returns that step (SB3's loop stores it)."""

    def __init__(self, venv: VecEnv, action: np.ndarray, step: VecEnvStepReturn) -> None:
        super().__init__(venv)
        self._action: np.ndarray | None = action
        self._step = step

    def step_async(self, actions: np.ndarray) -> None:
        if self._action is None or not np.array_equal(actions, self._action):
            raise RuntimeError("the learner acted otherwise than the lockstep step it was given")
        self._action = None

    def step_wait(self) -> VecEnvStepReturn:
        return self._step

    def reset(self) -> VecEnvObs:
        return self.venv.reset()


@contextmanager
def _acting_with(learner: MOSAIC, action: np.ndarray, buffer_action: np.ndarray) -> Iterator[None]:
    """SB3's loop asks the learner for its next action (``_sample_action``): it gets the one the batched actor drew."""

    def prepared(*args: Any, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
        return action, buffer_action

    learner._sample_action = prepared  # type: ignore[method-assign]
    try:
        yield
    finally:
        del learner._sample_action


@dataclass
class _StackedMLP:
    """The weights of n same-shaped MLPs stacked on a leading axis: ``weights[k]`` (n, in, out), ``biases[k]`` (n, 1, out)."""

    weights: list[nn.Parameter]
    biases: list[nn.Parameter]

    @classmethod
    def of(cls, networks: Sequence[Sequence[nn.Linear]]) -> "_StackedMLP":
        """Stack the linear layers of ``networks`` (each a list of ``nn.Linear``, the same shapes in each)."""
        depth = len(networks[0])
        weights = [nn.Parameter(th.stack([net[k].weight.detach().T for net in networks]).contiguous()) for k in range(depth)]
        biases = [nn.Parameter(th.stack([net[k].bias.detach()[None] for net in networks]).contiguous()) for k in range(depth)]
        return cls(weights, biases)

    def parameters(self) -> list[nn.Parameter]:
        return [tensor for pair in zip(self.weights, self.biases) for tensor in pair]

    def forward(self, inputs: th.Tensor, activation: nn.Module, last_activation: bool = False) -> th.Tensor:
        """
        :param inputs: (n, batch, in).
        :return: (n, batch, out), the activation after every layer but the last (and after it with ``last_activation``).
        """
        hidden = inputs
        for k, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            hidden = th.baddbmm(bias, hidden, weight)
            if last_activation or k + 1 < len(self.weights):
                hidden = activation(hidden)
        return hidden

    def write_to(self, networks: Sequence[Sequence[nn.Linear]]) -> None:
        """Copy each learner's slice back into its modules."""
        with th.no_grad():
            for i, net in enumerate(networks):
                for k, layer in enumerate(net):
                    layer.weight.copy_(self.weights[k][i].T)
                    layer.bias.copy_(self.biases[k][i, 0])


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [layer for layer in module.modules() if isinstance(layer, nn.Linear)]


class LockstepMOSAIC:
    """
    Train several :class:`~sb3_hip3.mosaic.MOSAIC` learners with one batched gradient step.

    ``train(gradient_steps)`` does, for every learner at once, what ``MOSAIC.train`` does for one (the same losses,
    stages, MGDA weights and temperature steps; see its docstring), reading each learner's own replay buffer, reference
    vector, constraint threshold, similarity and objective scale. ``learn(total_timesteps)`` runs SB3's off-policy
    loop for each learner in turn, one rollout each, then one batched ``train``. ``write_to_learners()`` copies the
    weights, temperatures and Adam states back into the learners, so that each one then saves, loads and trains on
    by itself (``learn`` calls it at its end).

    The learners must share what the batched network is: architecture (an ``MlpPolicy`` on a flat Box observation,
    no gSDE, no shared features extractor), Adam and its settings, batch size, learning rate, gamma, tau, target
    update interval, kappa and whether the temperature is learned; and they must stand at the same number of
    optimizer steps (all new, or all loaded from checkpoints of the same step). A clear error names what differs.

    With ``step_envs`` the rollouts are batched too: every learner's action comes from one pass of the batched actor
    and every env steps in one ``step_envs`` call (for envs of one world model, one pass of its network), after which
    SB3's loop of each learner stores its step as always. This needs rollouts of one step (``train_freq=1``) without
    action noise; before ``learning_starts`` (SB3's random actions) and otherwise each learner collects alone. The
    random draws are those of the learner-by-learner rollouts, so both ways collect the same steps up to the
    rounding of the batched products.

    :param learners: the MOSAIC models, each with its env (and its logger) set.
    :param step_envs: steps several of the learners' envs at once (:data:`JointStep`); ``None``: each learner's
        rollout steps its own env.
    """

    def __init__(self, learners: Sequence[MOSAIC], step_envs: JointStep | None = None) -> None:
        if not learners:
            raise ValueError("LockstepMOSAIC needs at least one learner")
        self.learners = list(learners)
        self.step_envs = step_envs
        self._check_compatible()
        first = self.learners[0]
        self.device = first.device
        self.activation = first.policy.actor.latent_pi[1] if len(first.policy.actor.latent_pi) > 1 else nn.ReLU()
        self.actor = _StackedMLP.of([self._actor_layers(learner) for learner in self.learners])
        self.critics = _StackedMLP.of([net for learner in self.learners for net in self._critic_layers(learner)])
        self.critic_targets = _StackedMLP.of([net for learner in self.learners for net in self._target_layers(learner)])
        self.learned_temperature = first.log_ent_coef is not None
        if self.learned_temperature:
            self.log_ent_coef = nn.Parameter(th.cat([learner.log_ent_coef.detach() for learner in self.learners]))  # type: ignore[union-attr]
        else:
            self.fixed_ent_coef = th.stack([learner.ent_coef_tensor.detach().reshape(()) for learner in self.learners])
        self.max_log_ent_coef = [
            math.inf if learner.max_ent_coef is None else math.log(learner.max_ent_coef) for learner in self.learners
        ]
        self._build_optimizers()

    # ------------------------------------------------------------------ layout

    @staticmethod
    def _actor_layers(learner: MOSAIC) -> list[nn.Linear]:
        """A learner's actor layers: its latent MLP's, then the mean's and the log std's heads."""
        actor = learner.policy.actor
        return [*_linears(actor.latent_pi), actor.mu, actor.log_std]  # type: ignore[list-item]

    @staticmethod
    def _critic_layers(learner: MOSAIC) -> list[list[nn.Linear]]:
        """Per learner, its four critics in the order ``Q_r`` twin 1, 2, ``Q_u`` twin 1, 2."""
        return [_linears(net) for critic in (learner.critic, learner.critic_u) for net in critic.q_networks]

    @staticmethod
    def _target_layers(learner: MOSAIC) -> list[list[nn.Linear]]:
        return [_linears(net) for critic in (learner.critic_target, learner.critic_u_target) for net in critic.q_networks]

    def _check_compatible(self) -> None:
        first = self.learners[0]
        for i, learner in enumerate(self.learners):
            if not isinstance(learner, MOSAIC):
                raise TypeError(f"learner {i} is a {type(learner).__name__}, not a MOSAIC")
            policy = learner.policy
            if not isinstance(policy.actor.features_extractor, FlattenExtractor) or policy.share_features_extractor:
                raise ValueError(f"learner {i}: lockstep training needs an MlpPolicy without a shared features extractor")
            if learner.use_sde or not isinstance(policy.actor.action_dist, SquashedDiagGaussianDistribution):
                raise ValueError(f"learner {i}: lockstep training does not support gSDE")
            if learner.n_steps != 1 or policy.critic.n_critics != 2 or learner.critic_u.n_critics != 2:
                raise ValueError(f"learner {i}: lockstep training needs 1-step returns and twin critics")
            shared = ("batch_size", "gamma", "tau", "target_update_interval", "kappa", "device", "learning_rate",
                      "ent_coef_learning_rate", "bounded_targets")  # fmt: skip
            for name in shared:
                if getattr(learner, name) != getattr(first, name):
                    raise ValueError(
                        f"learner {i}'s {name} is {getattr(learner, name)!r}, learner 0's {getattr(first, name)!r}: "
                        "lockstep learners must share it"
                    )
            if policy.optimizer_class is not th.optim.Adam or policy.optimizer_kwargs != first.policy.optimizer_kwargs:
                # Stacking is exact for Adam, whose step is elementwise; its state is what is stacked and written back.
                raise ValueError(f"learner {i}: lockstep learners need Adam with the same optimizer_kwargs")
            if (learner.log_ent_coef is None) != (first.log_ent_coef is None):
                raise ValueError(f"learner {i}: either every learner tunes its temperature or none does")
            shapes = [tuple(layer.weight.shape) for layer in self._actor_layers(learner)]
            shapes += [tuple(layer.weight.shape) for net in self._critic_layers(learner) for layer in net]
            first_shapes = [tuple(layer.weight.shape) for layer in self._actor_layers(first)]
            first_shapes += [tuple(layer.weight.shape) for net in self._critic_layers(first) for layer in net]
            if shapes != first_shapes:
                raise ValueError(f"learner {i}'s networks have other shapes than learner 0's: {shapes} vs {first_shapes}")
            if type(policy.actor.latent_pi[1] if len(policy.actor.latent_pi) > 1 else None) is not type(
                first.policy.actor.latent_pi[1] if len(first.policy.actor.latent_pi) > 1 else None
            ):
                raise ValueError(f"learner {i} uses another activation than learner 0")
        steps = {self._optimizer_step(learner) for learner in self.learners}
        if len(steps) > 1:
            raise ValueError(f"the learners stand at different optimizer steps {sorted(steps)}: lockstep needs one")

    @staticmethod
    def _optimizer_step(learner: MOSAIC) -> float:
        state = learner.actor.optimizer.state
        return float(next(iter(state.values()))["step"]) if state else 0.0

    # ------------------------------------------------------------------ optimizers

    def _build_optimizers(self) -> None:
        """One Adam per group (Adam is elementwise: stacked, each learner's slice steps as its own Adam would)."""
        first = self.learners[0]
        kwargs = dict(first.policy.optimizer_kwargs)
        learning_rate = first.lr_schedule(1.0)
        optimizer_class = first.policy.optimizer_class
        self.actor_optimizer = optimizer_class(self.actor.parameters(), lr=learning_rate, **kwargs)  # type: ignore[call-arg]
        self.critic_optimizer = optimizer_class(self.critics.parameters(), lr=learning_rate, **kwargs)  # type: ignore[call-arg]
        self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=learning_rate) if self.learned_temperature else None
        self._load_optimizer_states()

    def _groups(
        self,
    ) -> list[tuple[th.optim.Optimizer, list[nn.Parameter], list[list[tuple[th.optim.Optimizer, nn.Parameter]]]]]:
        """Per stacked optimizer: its tensors and, per tensor, each learner's (optimizer, parameter) slices in order."""
        groups = []
        actor_slices = []
        for k in range(len(self.actor.parameters())):
            layer, kind = divmod(k, 2)
            actor_slices.append(
                [
                    (
                        learner.actor.optimizer,
                        getattr(self._actor_layers(learner)[layer], "weight" if kind == 0 else "bias"),
                    )
                    for learner in self.learners
                ]
            )
        groups.append((self.actor_optimizer, self.actor.parameters(), actor_slices))
        critic_slices = []
        for k in range(len(self.critics.parameters())):
            layer, kind = divmod(k, 2)
            slices = []
            for learner in self.learners:
                for c, net in enumerate(self._critic_layers(learner)):
                    optimizer = (learner.critic if c < 2 else learner.critic_u).optimizer
                    slices.append((optimizer, getattr(net[layer], "weight" if kind == 0 else "bias")))
            critic_slices.append(slices)
        groups.append((self.critic_optimizer, self.critics.parameters(), critic_slices))
        if self.ent_coef_optimizer is not None:
            temperatures = [(learner.ent_coef_optimizer, learner.log_ent_coef) for learner in self.learners]
            groups.append((self.ent_coef_optimizer, [self.log_ent_coef], [temperatures]))  # type: ignore[list-item]
        return groups

    @staticmethod
    def _to_slice(value: th.Tensor, parameter: nn.Parameter, shape: th.Size) -> th.Tensor:
        """A learner's tensor (its parameter's shape) as its slice of a stacked tensor (``shape``): weights transposed."""
        return value.T if parameter.dim() == 2 else value.reshape(shape)

    @staticmethod
    def _from_slice(value: th.Tensor, parameter: nn.Parameter) -> th.Tensor:
        return (value.T if parameter.dim() == 2 else value.reshape(parameter.shape)).contiguous().clone()

    def _load_optimizer_states(self) -> None:
        """Each stacked tensor's Adam state from the learners' own optimizers (nothing when they have not stepped)."""
        for optimizer, tensors, slices in self._groups():
            for tensor, per_learner in zip(tensors, slices):
                states = [source.state.get(parameter) for source, parameter in per_learner]
                if not all(states):
                    continue
                optimizer.state[tensor] = {
                    "step": states[0]["step"].clone(),  # type: ignore[index]
                    **{
                        key: th.stack(
                            [
                                self._to_slice(state[key], parameter, tensor.shape[1:])  # type: ignore[index]
                                for state, (_, parameter) in zip(states, per_learner)
                            ]
                        ).contiguous()
                        for key in ("exp_avg", "exp_avg_sq")
                    },
                }

    def _write_optimizer_states(self) -> None:
        for optimizer, tensors, slices in self._groups():
            for tensor, per_learner in zip(tensors, slices):
                state = optimizer.state.get(tensor)
                if not state:
                    continue
                for i, (target, parameter) in enumerate(per_learner):
                    target.state[parameter] = {
                        "step": state["step"].clone(),
                        **{key: self._from_slice(state[key][i], parameter) for key in ("exp_avg", "exp_avg_sq")},
                    }

    # ------------------------------------------------------------------ networks

    def _actor_distribution(self, observations: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Mean and log std (n, batch, action_dim) of every learner's Gaussian before the tanh."""
        depth = len(self.actor.weights) - 2
        latent = _StackedMLP(self.actor.weights[:depth], self.actor.biases[:depth]).forward(
            observations, self.activation, last_activation=True
        )
        mean = th.baddbmm(self.actor.biases[depth], latent, self.actor.weights[depth])
        log_std = th.clamp(
            th.baddbmm(self.actor.biases[depth + 1], latent, self.actor.weights[depth + 1]), LOG_STD_MIN, LOG_STD_MAX
        )
        return mean, log_std

    def _standard_normal(self, shape: tuple[int, ...]) -> th.Tensor:
        """The reparameterisation noise, drawn as SB3's distribution draws it (so one learner draws what it would alone)."""
        return th.empty(shape, device=self.device).normal_()

    def _action_log_prob(self, observations: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Squashed actions (n, batch, action_dim) and their log-probabilities (n, batch, 1), SB3's formulas."""
        mean, log_std = self._actor_distribution(observations)
        std = th.ones_like(mean) * log_std.exp()
        noise = th.stack([self._standard_normal(mean.shape[1:]) for _ in range(mean.shape[0])])
        gaussian = mean + noise * std
        actions = th.tanh(gaussian)
        log_prob = th.distributions.Normal(mean, std).log_prob(gaussian).sum(dim=-1)
        log_prob = log_prob - th.sum(th.log(1 - actions**2 + SQUASH_EPSILON), dim=-1)
        return actions, log_prob.unsqueeze(-1)

    @staticmethod
    def _critic_inputs(observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Each learner's ``(s, a)`` once per critic, (n * 4, batch, obs_dim + action_dim): learner i's at 4i to 4i + 3."""
        n, batch = observations.shape[:2]
        inputs = th.cat([observations, actions], dim=-1)
        return inputs[:, None].expand(n, 4, batch, inputs.shape[-1]).reshape(n * 4, batch, inputs.shape[-1])

    def _q_values(self, network: _StackedMLP, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The four critics of every learner: (n, 4, batch, 1) from observations and actions (n, batch, .)."""
        n = observations.shape[0]
        return network.forward(self._critic_inputs(observations, actions), self.activation).reshape(n, 4, -1, 1)

    # ------------------------------------------------------------------ the batched gradient step

    def _sample(self) -> MultiObjectiveReplayBufferSamples:
        """Each learner's own batch from its own buffer, stacked: every field (n, batch, .)."""
        batches = [
            learner.replay_buffer.sample(learner.batch_size, env=learner._vec_normalize_env) for learner in self.learners
        ]
        fields = {}
        for name in MultiObjectiveReplayBufferSamples._fields:
            values = [getattr(batch, name) for batch in batches]
            fields[name] = None if values[0] is None else th.stack(values)
        return MultiObjectiveReplayBufferSamples(**fields)  # type: ignore[arg-type]

    def train(self, gradient_steps: int) -> None:
        """``gradient_steps`` batched updates of every learner (``MOSAIC.train``'s steps 1-5 each)."""
        n = len(self.learners)
        first = self.learners[0]
        learning_rate = first.lr_schedule(first._current_progress_remaining)
        rates = (learning_rate, learning_rate, first.ent_coef_learning_rate or learning_rate)
        for optimizer, rate in zip((self.actor_optimizer, self.critic_optimizer, self.ent_coef_optimizer), rates):
            if optimizer is not None:
                for group in optimizer.param_groups:
                    group["lr"] = rate
        for learner in self.learners:
            learner.logger.record("train/learning_rate", learning_rate)
        references = [
            th.as_tensor(learner.reference_vector, dtype=th.float32, device=self.device) for learner in self.learners
        ]
        logs: list[dict[str, list[float]]] = [{} for _ in range(n)]
        actor_parameters = self.actor.parameters()
        # The buffers do not change during one call: their bounds hold for every step of it.
        value_bounds = None
        if first.bounded_targets:
            value_bounds = th.tensor([learner.target_value_bounds() for learner in self.learners], device=self.device)

        for gradient_step in range(gradient_steps):
            data = self._sample()
            actions_pi, log_prob = self._action_log_prob(data.observations)

            ent_coef = self._temperature_step(log_prob, logs)
            with th.no_grad():
                next_actions, _ = self._action_log_prob(data.next_observations)
            self._critics_step(data, next_actions, logs, value_bounds)

            scales = [learner.current_objective_scale() for learner in self.learners]
            policy_inputs = self._critic_inputs(data.observations, actions_pi)
            q = self.critics.forward(policy_inputs, self.activation).reshape(n, 4, -1, 1)
            q_r = th.min(q[:, 0], q[:, 1])
            q_u = th.min(q[:, 2], q[:, 3])
            reward_spans = th.tensor([scale.reward_span for scale in scales], device=self.device)
            utility_spans = th.tensor([scale.utility_span for scale in scales], device=self.device)
            g_r = (q_r / reward_spans[:, None, None]).mean(dim=(1, 2))
            g_u = (q_u / utility_spans[:, None, None]).mean(dim=(1, 2))
            entropy_bonus = -(ent_coef[:, None, None] * log_prob).mean(dim=(1, 2))
            mean_q_r, mean_q_u = q_r.mean(dim=(1, 2)).detach(), q_u.mean(dim=(1, 2)).detach()

            plans = []
            for i, (learner, scale) in enumerate(zip(self.learners, scales)):
                j_norm = th.stack(scale.normalize(mean_q_r[i], mean_q_u[i]))
                psi, psi_gradient = learner._alignment_and_gradient(j_norm, references[i])
                objectives = j_norm.cpu().numpy().astype(np.float64)
                plans.append((psi, psi_gradient, objectives, psi < learner.constraint_threshold))

            weights = self._actor_step(g_r, g_u, entropy_bonus, actions_pi, policy_inputs, plans, actor_parameters, logs)
            for i, (psi, _, objectives, _) in enumerate(plans):
                log = logs[i]
                for key, value in (("psi", psi), ("J_r", objectives[0]), ("J_u", objectives[1])):
                    log.setdefault(key, []).append(float(value))
                w_r, w_u = weights[i]
                actor_objective = w_r * g_r[i].item() + w_u * g_u[i].item() + entropy_bonus[i].item()
                log.setdefault("actor_loss", []).append(-actor_objective)

            if gradient_step % first.target_update_interval == 0:
                polyak_update(self.critics.parameters(), self.critic_targets.parameters(), first.tau)

        for learner, log in zip(self.learners, logs):
            learner._n_updates += gradient_steps
            learner.logger.record("train/n_updates", learner._n_updates, exclude="tensorboard")
            for key, values in log.items():
                learner.logger.record(f"train/{key}", float(np.mean(values)))

    def _temperature_step(self, log_prob: th.Tensor, logs: list[dict[str, list[float]]]) -> th.Tensor:
        """Each learner's alpha (n,) before this step, and (when learned) one step of SAC's temperature loss each."""
        if self.ent_coef_optimizer is None:
            ent_coef = self.fixed_ent_coef
        else:
            ent_coef = th.exp(self.log_ent_coef.detach())
            targets = th.tensor([float(learner.target_entropy) for learner in self.learners], device=self.device)
            per_learner = -(self.log_ent_coef[:, None, None] * (log_prob + targets[:, None, None]).detach()).mean(dim=(1, 2))
            self.ent_coef_optimizer.zero_grad()
            per_learner.sum().backward()
            self.ent_coef_optimizer.step()
            with th.no_grad():
                self.log_ent_coef.copy_(th.minimum(self.log_ent_coef, th.tensor(self.max_log_ent_coef, device=self.device)))
            for log, loss in zip(logs, per_learner.tolist()):
                log.setdefault("ent_coef_loss", []).append(loss)
        for log, value in zip(logs, ent_coef.tolist()):
            log.setdefault("ent_coef", []).append(value)
        return ent_coef

    def _critics_step(
        self,
        data: MultiObjectiveReplayBufferSamples,
        next_actions: th.Tensor,
        logs: list[dict[str, list[float]]],
        value_bounds: th.Tensor | None = None,
    ) -> None:
        """
        Every learner's four critics, one TD step (Alg. 2 lines 8-11), one backward pass.

        :param value_bounds: each learner's :meth:`MOSAIC.target_value_bounds`, (n, 2 pairs, 2 ends), to clip its
            next-state values to; ``None``: no clip.
        """
        first = self.learners[0]
        discounts = data.discounts if data.discounts is not None else first.gamma
        utilities = th.exp(-data.uncertainties / first.kappa)
        with th.no_grad():
            next_q = self._q_values(self.critic_targets, data.next_observations, next_actions)
            not_done = (1 - data.dones) * discounts
            next_r, next_u = th.min(next_q[:, 0], next_q[:, 1]), th.min(next_q[:, 2], next_q[:, 3])
            if value_bounds is not None:
                # Broadcast over each learner's batch.
                bounds = value_bounds[:, :, :, None, None]
                clipped_r = next_r.clamp(bounds[:, 0, 0], bounds[:, 0, 1])
                clipped_u = next_u.clamp(bounds[:, 1, 0], bounds[:, 1, 1])
                pairs = ((clipped_r, next_r), (clipped_u, next_u))
                shares = [(clipped != value).float().mean(dim=(1, 2)) for clipped, value in pairs]
                for log, (share_r, share_u) in zip(logs, th.stack(shares, dim=1).tolist()):
                    log.setdefault("clipped_r", []).append(share_r)
                    log.setdefault("clipped_u", []).append(share_u)
                next_r, next_u = clipped_r, clipped_u
            target_r = data.rewards + not_done * next_r
            target_u = utilities + not_done * next_u
            targets = th.stack([target_r, target_r, target_u, target_u], dim=1)
        current = self._q_values(self.critics, data.observations, data.actions)
        # Per learner and critic F.mse_loss's mean over the batch; each pair's loss is 0.5 times its twins' sum.
        errors = ((current - targets) ** 2).mean(dim=(2, 3))
        losses = 0.5 * errors[:, 0:2].sum(dim=1), 0.5 * errors[:, 2:4].sum(dim=1)
        self.critic_optimizer.zero_grad()
        (losses[0].sum() + losses[1].sum()).backward()
        self.critic_optimizer.step()
        for log, loss_r, loss_u in zip(logs, losses[0].tolist(), losses[1].tolist()):
            log.setdefault("critic_loss", []).append(loss_r)
            log.setdefault("critic_u_loss", []).append(loss_u)

    def _actor_step(
        self,
        g_r: th.Tensor,
        g_u: th.Tensor,
        entropy_bonus: th.Tensor,
        actions_pi: th.Tensor,
        policy_inputs: th.Tensor,
        plans: list[tuple[float, np.ndarray, np.ndarray, bool]],
        parameters: list[nn.Parameter],
        logs: list[dict[str, list[float]]],
    ) -> list[tuple[float, float]]:
        """
        Every learner's actor step (Alg. 2 lines 12-19): its own stage, its own MGDA weights.

        One backward pass through the critics gives, per learner, ``a_r = dG_r/da`` and ``a_u = dG_u/da`` at the
        batch's actions (``policy_inputs`` holds each critic's own copy of them, so the two pairs' gradients come apart).
        A learner's step is ``w_r grad G_r + w_u grad G_u + grad H``: ``(w_r, w_u)`` is ``(1, 0)`` or ``(0, 1)`` in the
        correction stage and MGDA's weights in the ascent stage, from the Gram matrix of ``(a_r, a_u)`` (MGDA-UB) or of
        their actor-parameter gradients (exact MGDA, two more actor passes, taken only when some learner needs them).
        The learners share no weight, so each learner's slice of a gradient of the sum over learners is its own.

        :param g_r: ``G_r`` per learner (n,); ``g_u`` and ``entropy_bonus`` likewise.
        :param actions_pi: the batch's reparameterised actions (n, batch, action_dim).
        :param policy_inputs: the critics' inputs ``(s, actions_pi)`` (n * 4, batch, obs_dim + action_dim).
        :return: per learner, its weights ``(w_r, w_u)``.
        """
        n, action_dim = len(self.learners), actions_pi.shape[-1]
        per_critic = th.autograd.grad((g_r + g_u).sum(), policy_inputs, retain_graph=True)[0]
        per_critic = per_critic.reshape(n, 4, *per_critic.shape[1:])[..., -action_dim:]
        a_r, a_u = per_critic[:, 0] + per_critic[:, 1], per_critic[:, 2] + per_critic[:, 3]
        exact = [not plan[3] and learner.ascent_gram == "parameters" for learner, plan in zip(self.learners, plans)]
        parameter_gradients = None
        if any(exact):
            parameter_gradients = [
                th.autograd.grad(actions_pi, parameters, grad_outputs=a, retain_graph=True) for a in (a_r, a_u)
            ]
            flat = th.stack([th.cat([g.reshape(n, -1) for g in grads], dim=1) for grads in parameter_gradients], dim=1)
            parameter_grams = (flat.double() @ flat.double().transpose(1, 2)).cpu().numpy()
        flat_actions = th.stack([a_r.reshape(n, -1), a_u.reshape(n, -1)], dim=1).double()
        action_grams = (flat_actions @ flat_actions.transpose(1, 2)).cpu().numpy()

        weights: list[tuple[float, float]] = []
        betas: list[np.ndarray] = []
        for i, (learner, plan) in enumerate(zip(self.learners, plans)):
            if plan[3]:
                w = correction_weights(plan[2], learner.reference_vector)
                beta = np.append(w, 0.0)
            else:
                beta, w = ascent_weights(parameter_grams[i] if exact[i] else action_grams[i], plan[1])
                w = learner._scale_ascent(w)
            weights.append((float(w[0]), float(w[1])))
            betas.append(beta)
        w_r = th.tensor([w[0] for w in weights], device=self.device, dtype=actions_pi.dtype)
        w_u = th.tensor([w[1] for w in weights], device=self.device, dtype=actions_pi.dtype)
        if parameter_gradients is None:
            # One actor pass for the weighted objectives (through the actions) and the entropy bonus together.
            combined = w_r[:, None, None] * a_r + w_u[:, None, None] * a_u
            step = th.autograd.grad([actions_pi, entropy_bonus.sum()], parameters, grad_outputs=[combined, None])
        else:
            entropy_gradients = th.autograd.grad(entropy_bonus.sum(), parameters)
            step = tuple(
                w_r.reshape((n,) + (1,) * (g_r_k.dim() - 1)) * g_r_k
                + w_u.reshape((n,) + (1,) * (g_u_k.dim() - 1)) * g_u_k
                + g_h
                for g_r_k, g_u_k, g_h in zip(*parameter_gradients, entropy_gradients)
            )
        self.actor_optimizer.zero_grad()
        for parameter, gradient in zip(parameters, step):
            parameter.grad = -gradient
        self.actor_optimizer.step()
        for log, correcting, beta, pair in zip(logs, (plan[3] for plan in plans), betas, weights):
            stage = CORRECTION if correcting else ASCENT
            for key, value in zip(("stage", "beta_r", "beta_u", "beta_psi", "weight_r", "weight_u"), (stage, *beta, *pair)):
                log.setdefault(key, []).append(float(value))
        return weights

    # ------------------------------------------------------------------ the loop

    def learn(
        self, total_timesteps: int, reset_num_timesteps: bool = True, log_interval: int | None = None
    ) -> "LockstepMOSAIC":
        """
        ``total_timesteps`` env steps for every learner: SB3's off-policy loop, one rollout of each learner (with its
        current actor) and then one batched :meth:`train` of all, until each has collected its steps.

        :param total_timesteps: env steps per learner (as ``MOSAIC.learn``'s).
        :param reset_num_timesteps: as SB3's (``False`` goes on from each learner's ``num_timesteps``).
        :param log_interval: as SB3's, in episodes; ``None`` leaves dumping the logs to the caller.
        """
        first = self.learners[0]
        for name in ("gradient_steps", "train_freq"):
            values = {repr(getattr(learner, name)) for learner in self.learners}
            if len(values) > 1:
                raise ValueError(f"lockstep learners must share {name}, got {sorted(values)}")
        if first.gradient_steps < 0:
            raise ValueError("lockstep learners need a fixed number of gradient_steps per rollout")
        setups = [
            learner._setup_learn(total_timesteps, None, reset_num_timesteps, "MOSAIC", False) for learner in self.learners
        ]
        warm_up = {max(learner.learning_starts - learner.num_timesteps, 0) for learner in self.learners}
        if len(warm_up) > 1:
            raise ValueError(f"lockstep learners must have as many steps left before learning_starts, got {sorted(warm_up)}")
        for callback in (callback for _, callback in setups):
            callback.on_training_start(locals(), globals())
        together = self.step_envs is not None and all(
            learner.train_freq.frequency == 1  # type: ignore[union-attr]
            and learner.train_freq.unit == TrainFrequencyUnit.STEP  # type: ignore[union-attr]
            and learner.action_noise is None
            for learner in self.learners
        )
        while any(learner.num_timesteps < total for learner, (total, _) in zip(self.learners, setups)):
            self.write_actors()
            for learner, (_, callback), (env, acting) in zip(self.learners, setups, self._rollout_envs(together)):
                with acting:
                    learner.collect_rollouts(
                        env,
                        train_freq=learner.train_freq,  # type: ignore[arg-type]
                        action_noise=learner.action_noise,
                        callback=callback,
                        learning_starts=learner.learning_starts,
                        replay_buffer=learner.replay_buffer,  # type: ignore[arg-type]
                        log_interval=log_interval,  # type: ignore[arg-type]
                    )
            if all(0 < learner.num_timesteps and learner.learning_starts < learner.num_timesteps for learner in self.learners):
                if first.gradient_steps > 0:
                    self.train(first.gradient_steps)
        self.write_to_learners()
        for _, callback in setups:
            callback.on_training_end()
        return self

    def _rollout_envs(self, together: bool) -> list[tuple[VecEnv, AbstractContextManager[None]]]:
        """
        Per learner, the env its next one-step rollout steps and the context it acts in: when the rollouts are batched
        (``together``, every learner past ``learning_starts``), its step already taken and the action that took it;
        otherwise its own env, acting as SB3 acts.
        """
        if not together or any(learner.num_timesteps < learner.learning_starts for learner in self.learners):
            return [(learner.env, nullcontext()) for learner in self.learners]  # type: ignore[misc]
        actions = self._sample_actions()
        assert self.step_envs is not None
        steps = self.step_envs([learner.env for learner in self.learners], [action for action, _ in actions])  # type: ignore[misc]
        return [
            (_SteppedVecEnv(learner.env, action, step), _acting_with(learner, action, buffer_action))  # type: ignore[arg-type]
            for learner, (action, buffer_action), step in zip(self.learners, actions, steps)
        ]

    @th.no_grad()
    def _sample_actions(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """
        Every learner's exploration action at its last observation from one pass of the batched actor: per learner
        what SB3's ``_sample_action`` returns, the env action and the buffer's ``[-1, 1]`` action.
        """
        observations = th.stack(
            [th.as_tensor(learner._last_obs, dtype=th.float32, device=self.device) for learner in self.learners]  # type: ignore[arg-type]
        )
        squashed = self._action_log_prob(observations)[0].cpu().numpy()
        actions = []
        for learner, learner_actions in zip(self.learners, squashed):
            # SB3's predict returns env-unit actions and _sample_action rescales them: the same round trip.
            policy = learner.policy
            buffer_action = policy.scale_action(policy.unscale_action(learner_actions))
            actions.append((policy.unscale_action(buffer_action), buffer_action))
        return actions

    # ------------------------------------------------------------------ back to the learners

    def write_actors(self) -> None:
        """Every learner's actor as the batched network holds it (what its next rollout acts with)."""
        self.actor.write_to([self._actor_layers(learner) for learner in self.learners])

    def write_to_learners(self) -> None:
        """Weights, targets, temperatures and Adam states back into each learner (it then saves and trains alone)."""
        self.write_actors()
        self.critics.write_to([net for learner in self.learners for net in self._critic_layers(learner)])
        self.critic_targets.write_to([net for learner in self.learners for net in self._target_layers(learner)])
        if self.learned_temperature:
            with th.no_grad():
                for i, learner in enumerate(self.learners):
                    learner.log_ent_coef.copy_(self.log_ent_coef[i : i + 1])  # type: ignore[union-attr]
        self._write_optimizer_states()
