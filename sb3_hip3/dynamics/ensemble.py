"""
Probabilistic ensemble world model (PETS / MBPO / MOPO recipe, HiP3 Appendix A.5).

Each of ``n_models`` members is a Gaussian MLP that maps a normalized ``(obs, action)`` to the mean and
log-variance of ``(next_obs - obs, reward)``. All members run in one batched forward pass (``torch.baddbmm``
over a leading member dimension). Training is maximum likelihood on bootstrapped mini-batches with a holdout
split for early stopping; the ``n_elites`` members with the lowest holdout error are the ones used for prediction.
"""

import io
import itertools
import json
import os
import pickle
from collections.abc import Mapping, Sequence
from typing import Any, BinaryIO

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_device
from torch import nn
from tqdm.auto import tqdm

from sb3_hip3.common.io import atomic_path

#: MBPO's per-layer L2 weight decay for its four 200-unit hidden layers and the output layer.
MBPO_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)

#: Ways to turn the elites' Gaussians into one uncertainty per transition (see :class:`ProbabilisticEnsemble`).
UNCERTAINTY_MEASURES = ("total", "aleatoric", "disagreement")


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers applied in one batched matmul.

    :param n_members: ensemble size E.
    :param in_features: input width.
    :param out_features: output width.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.zeros(n_members, 1, out_features))
        # MBPO's initialisation: truncated normal with std 1 / (2 sqrt(fan_in)).
        std = 1.0 / (2.0 * np.sqrt(in_features))
        nn.init.trunc_normal_(self.weight, std=std, a=-2 * std, b=2 * std)

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """
        :param x: inputs of shape (E', batch, in_features), E' = E or ``len(members)``.
        :param members: optional member indices, to run only those members (e.g. the elites).
        :return: outputs of shape (E', batch, out_features).
        """
        if members is None:
            return th.baddbmm(self.bias, x, self.weight)
        return th.baddbmm(self.bias[members], x, self.weight[members])


class GaussianEnsembleNetwork(nn.Module):
    """
    The ensemble's torch module: E Gaussian MLPs with soft-bounded log-variance.

    :param n_members: ensemble size E.
    :param input_dim: obs_dim + action_dim.
    :param output_dim: obs_dim + 1 (delta observation, reward).
    :param hidden_sizes: width of each hidden layer.
    :param activation_fn: activation between layers (MBPO uses swish = SiLU).
    """

    def __init__(
        self,
        n_members: int,
        input_dim: int,
        output_dim: int,
        hidden_sizes: Sequence[int],
        activation_fn: type[nn.Module] = nn.SiLU,
    ) -> None:
        super().__init__()
        sizes = [input_dim, *hidden_sizes]
        self.hidden = nn.ModuleList(EnsembleLinear(n_members, d_in, d_out) for d_in, d_out in itertools.pairwise(sizes))
        self.output = EnsembleLinear(n_members, sizes[-1], 2 * output_dim)
        self.activation = activation_fn()
        self.output_dim = output_dim
        # Learned bounds on the log-variance (PETS): the network cannot claim more certainty, or more doubt,
        # than it has seen on the training data, which keeps the NLL well conditioned off the data.
        self.max_logvar = nn.Parameter(th.full((1, 1, output_dim), 0.5))
        self.min_logvar = nn.Parameter(th.full((1, 1, output_dim), -10.0))

    @property
    def layers(self) -> list[EnsembleLinear]:
        return [*self.hidden, self.output]

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """
        :param x: normalized inputs, shape (E', batch, input_dim).
        :param members: optional member indices to run (E' = len(members)).
        :return: mean and log-variance, each of shape (E', batch, output_dim).
        """
        for layer in self.hidden:
            x = self.activation(layer(x, members))
        mean, logvar = self.output(x, members).chunk(2, dim=-1)
        logvar = self.max_logvar - nn.functional.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + nn.functional.softplus(logvar - self.min_logvar)
        return mean, logvar


def _as_transition_arrays(data: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read (observations, actions, rewards, next_observations) from a dataset object or a mapping."""
    keys = ("observations", "actions", "rewards", "next_observations")
    try:
        if isinstance(data, Mapping):
            arrays = [np.asarray(data[key], dtype=np.float32) for key in keys]
        else:
            arrays = [np.asarray(getattr(data, key), dtype=np.float32) for key in keys]
    except (KeyError, AttributeError) as error:
        raise ValueError(f"Dataset for the ensemble must provide {', '.join(keys)}; missing {error}") from error
    obs, actions, rewards, next_obs = arrays
    return obs, actions, rewards.reshape(-1), next_obs


class ProbabilisticEnsemble:
    """
    Bootstrap ensemble of Gaussian MLPs predicting ``(next_obs - obs, reward)`` from ``(obs, action)``.

    The recipe is MBPO's / MOPO's (HiP3 Table 2): 7 members, the 5 best on holdout are elites, 4 hidden layers
    of 200 swish units, per-layer weight decay, Adam with learning rate 1e-3, batch size 256, holdout ratio 0.2
    (at most ``max_holdout`` transitions), soft-bounded log-variance, early stopping once no member improves its
    holdout error by more than ``improvement_threshold`` (relative) for ``patience`` epochs. The best weights of
    each member are restored at the end of :meth:`fit`.

    Inputs are standardized with the mean / std of the training inputs seen by the first :meth:`fit`; later
    fits keep that normalizer unless ``refit_normalizer=True``, so warm-started weights see the same input space.

    :param observation_space: a 1-D ``Box``; observations are float vectors of shape (obs_dim,).
    :param action_space: a 1-D ``Box``; actions of shape (action_dim,).
    :param n_models: ensemble size.
    :param n_elites: members used by :meth:`predict`.
    :param hidden_sizes: widths of the hidden layers.
    :param weight_decays: L2 coefficient per layer (hidden layers then output); ``None`` = MBPO's values for
        four hidden layers, else a linear ramp from 2.5e-5 to 1e-4.
    :param learning_rate: Adam learning rate.
    :param batch_size: mini-batch size per member.
    :param holdout_ratio: fraction of the data held out for early stopping and elite selection.
    :param max_holdout: cap on the holdout size (MBPO uses 5000).
    :param patience: epochs without improvement before stopping.
    :param improvement_threshold: relative holdout improvement that counts as progress.
    :param logvar_bound_coef: weight of the penalty that keeps the log-variance bounds tight.
    :param predict_batch_size: rows per forward pass in :meth:`predict` (bounds memory at 50,000 rows).
    :param uncertainty: how ``u(s, a) = max_i ||sigma_i(s, a)||`` (A.4) reads ``sigma_i``, the spread of elite i:

        - ``"aleatoric"``: its own predicted std, literally A.4 / MOPO.
        - ``"total"``: its std around the elites' mean prediction, ``sigma_i^2 = var_i + (mu_i - mu)^2``.
        - ``"disagreement"`` (default, P3's): ``||mu_i - mu||`` alone, the ensemble's epistemic spread.

        Why the default is not the literal A.4: measured on every ready dataset (``benchmarks/results/uncertainty.md``,
        the mini ensemble fitted to early stopping), the model's own predicted noise dominates ``"aleatoric"`` and
        ``"total"`` on the data (HalfCheetah random: median 3.46 of 3.54), so u_hat = exp(-u / kappa) is flat there
        and saturates for any kappa that suits Hopper; and off the data (states one data std away) the disagreement
        separates best on all six datasets of the three families (the probability that a data transition has the
        higher u_hat: 0.955-0.998, against 0.902-0.981 for ``"total"`` and 0.816-0.875 for ``"aleatoric"``).
    :param seed: seed for weight initialisation, data splits, bootstrap and sampling.
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
    :param verbose: 0 silent, 1 prints a summary per fit.
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        n_models: int = 7,
        n_elites: int = 5,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        weight_decays: Sequence[float] | None = None,
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_holdout: int = 5000,
        patience: int = 5,
        improvement_threshold: float = 0.01,
        logvar_bound_coef: float = 0.01,
        predict_batch_size: int = 16384,
        uncertainty: str = "disagreement",
        seed: int | None = None,
        device: th.device | str = "auto",
        verbose: int = 0,
    ) -> None:
        if not (isinstance(observation_space, spaces.Box) and len(observation_space.shape) == 1):
            raise ValueError(f"observation_space must be a 1-D gymnasium Box, got {observation_space}")
        if not (isinstance(action_space, spaces.Box) and len(action_space.shape) == 1):
            raise ValueError(f"action_space must be a 1-D gymnasium Box, got {action_space}")
        if uncertainty not in UNCERTAINTY_MEASURES:
            raise ValueError(f"uncertainty must be one of {UNCERTAINTY_MEASURES}, got {uncertainty!r}")
        if not 1 <= n_elites <= n_models:
            raise ValueError(f"n_elites must be in [1, n_models={n_models}], got {n_elites}")
        n_layers = len(hidden_sizes) + 1
        if weight_decays is None:
            use_mbpo = n_layers == len(MBPO_WEIGHT_DECAYS)
            weight_decays = MBPO_WEIGHT_DECAYS if use_mbpo else tuple(np.linspace(2.5e-5, 1e-4, n_layers).tolist())
        if len(weight_decays) != n_layers:
            raise ValueError(f"weight_decays needs one value per layer ({n_layers}), got {len(weight_decays)}")

        self.observation_space = observation_space
        self.action_space = action_space
        self.obs_dim = int(observation_space.shape[0])
        self.action_dim = int(action_space.shape[0])
        self.n_models = n_models
        self.n_elites = n_elites
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.weight_decays = tuple(float(w) for w in weight_decays)
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.holdout_ratio = holdout_ratio
        self.max_holdout = max_holdout
        self.patience = patience
        self.improvement_threshold = improvement_threshold
        self.logvar_bound_coef = logvar_bound_coef
        self.predict_batch_size = predict_batch_size
        self.uncertainty = uncertainty
        self.seed = seed
        self.device = get_device(device)
        self.verbose = verbose

        self.rng = np.random.default_rng(seed)
        self.generator = th.Generator(device=self.device)
        self.generator.manual_seed(int(self.rng.integers(2**63)))
        with th.random.fork_rng(devices=[]):
            th.manual_seed(int(self.rng.integers(2**63)))
            self.network = GaussianEnsembleNetwork(
                n_models, self.obs_dim + self.action_dim, self.obs_dim + 1, self.hidden_sizes
            ).to(self.device)
        self.optimizer = th.optim.Adam(self.network.parameters(), lr=learning_rate)
        self.input_mean = th.zeros(self.obs_dim + self.action_dim, device=self.device)
        self.input_std = th.ones(self.obs_dim + self.action_dim, device=self.device)
        self.normalizer_fitted = False
        self.elites = th.arange(n_elites, device=self.device)
        self.holdout_mse = np.full(n_models, np.inf)

    # ------------------------------------------------------------------ training

    def _normalize(self, inputs: th.Tensor) -> th.Tensor:
        return (inputs - self.input_mean) / self.input_std

    def _fit_normalizer(self, inputs: np.ndarray) -> None:
        std = inputs.std(axis=0)
        # Constant inputs (e.g. a dimension the data never moves) would divide by zero.
        std[std < 1e-6] = 1.0
        self.input_mean = th.as_tensor(inputs.mean(axis=0), device=self.device)
        self.input_std = th.as_tensor(std, device=self.device)
        self.normalizer_fitted = True

    def _weight_decay_loss(self) -> th.Tensor:
        penalties = [decay * 0.5 * layer.weight.pow(2).sum() for decay, layer in zip(self.weight_decays, self.network.layers)]
        return th.stack(penalties).sum()

    @th.no_grad()
    def _holdout_errors(self, inputs: th.Tensor, targets: th.Tensor) -> np.ndarray:
        """Mean squared error of each member's mean prediction, shape (n_models,)."""
        errors = th.zeros(self.n_models, device=self.device)
        for start in range(0, inputs.shape[0], self.predict_batch_size):
            x = self._normalize(inputs[start : start + self.predict_batch_size])
            mean, _ = self.network(x.unsqueeze(0).expand(self.n_models, -1, -1))
            errors += (mean - targets[start : start + self.predict_batch_size]).pow(2).mean(dim=-1).sum(dim=-1)
        return (errors / inputs.shape[0]).cpu().numpy()

    def _train_step(self, inputs: th.Tensor, targets: th.Tensor) -> float:
        """One Gaussian-NLL step on per-member batches of shape (E, batch, ·); returns the NLL part of the loss."""
        mean, logvar = self.network(self._normalize(inputs))
        nll = (((mean - targets) ** 2) * th.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
        bound_penalty = self.logvar_bound_coef * (self.network.max_logvar.sum() - self.network.min_logvar.sum())
        loss = nll + bound_penalty + self._weight_decay_loss()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return float(nll.item())

    def _member_state(self, member: int) -> dict[str, th.Tensor]:
        return {name: p[member].detach().clone() for name, p in self.network.named_parameters() if "logvar" not in name}

    def _load_member_state(self, member: int, state: dict[str, th.Tensor]) -> None:
        with th.no_grad():
            for name, p in self.network.named_parameters():
                if name in state:
                    p[member].copy_(state[name])

    def fit(
        self,
        dataset: Any,
        max_epochs: int | None = None,
        refit_normalizer: bool = False,
        progress_bar: bool = False,
        logger: Logger | None = None,
    ) -> dict[str, Any]:
        """
        Train (or keep training) the ensemble by maximum likelihood, with early stopping on a holdout split.

        Calling ``fit`` again continues from the current weights and optimizer state (the online stage retrains on
        the growing real-environment buffer this way). A member's weights are only replaced when its holdout error
        improves, so a later fit never leaves a member worse on its holdout set than it started.

        :param dataset: an :class:`~sb3_hip3.data.OfflineDataset` or any object / mapping with ``observations``
            (N, obs_dim), ``actions`` (N, action_dim), ``rewards`` (N,) and ``next_observations`` (N, obs_dim).
        :param max_epochs: cap on passes over the training split; ``None`` trains until early stopping.
        :param refit_normalizer: recompute the input normalizer on this data (always done on the first fit).
        :param progress_bar: show a tqdm bar over epochs.
        :param logger: an SB3 logger; records ``model/*`` keys and dumps nothing itself.
        :return: metrics: ``holdout_mse`` (mean over elites), ``holdout_mse_per_model`` (n_models,),
            ``train_nll``, ``epochs``, ``elites``, ``n_train``, ``n_holdout``.
        """
        obs, actions, rewards, next_obs = _as_transition_arrays(dataset)
        n = obs.shape[0]
        if (
            obs.shape[1:] != (self.obs_dim,)
            or next_obs.shape[1:] != (self.obs_dim,)
            or actions.shape[1:] != (self.action_dim,)
        ):
            raise ValueError(
                f"Dataset shapes obs {obs.shape}, actions {actions.shape}, next_obs {next_obs.shape} do not match the "
                f"ensemble's obs_dim={self.obs_dim}, action_dim={self.action_dim}"
            )
        if not (len(actions) == len(rewards) == len(next_obs) == n) or n < 2:
            raise ValueError(f"Dataset needs at least 2 transitions of matching lengths, got {n}")
        inputs = np.concatenate([obs, actions], axis=1)
        targets = np.concatenate([next_obs - obs, rewards[:, None]], axis=1)
        for name, array in (("inputs", inputs), ("targets", targets)):
            if not np.isfinite(array).all():
                raise ValueError(f"Dataset {name} contain non-finite values; clean the dataset before fitting")

        permutation = self.rng.permutation(n)
        n_holdout = int(min(max(1, round(n * self.holdout_ratio)), self.max_holdout, n - 1))
        holdout_idx, train_idx = permutation[:n_holdout], permutation[n_holdout:]
        if refit_normalizer or not self.normalizer_fitted:
            self._fit_normalizer(inputs[train_idx])

        to_tensor = lambda a: th.as_tensor(a, device=self.device)  # noqa: E731
        train_x, train_y = to_tensor(inputs[train_idx]), to_tensor(targets[train_idx])
        holdout_x, holdout_y = to_tensor(inputs[holdout_idx]), to_tensor(targets[holdout_idx])
        n_train = len(train_idx)

        best = self._holdout_errors(holdout_x, holdout_y)
        best_states = [self._member_state(i) for i in range(self.n_models)]
        epochs_since_update, epoch, train_nll = 0, 0, float("nan")
        # Bootstrap: each member trains on its own resample (with replacement) of the training split.
        bootstrap = th.as_tensor(self.rng.integers(n_train, size=(self.n_models, n_train)), device=self.device)
        bar = tqdm(total=max_epochs, desc="ensemble fit", unit="epoch", disable=not progress_bar)
        self.network.train()
        while max_epochs is None or epoch < max_epochs:
            order = th.argsort(th.rand(self.n_models, n_train, generator=self.generator, device=self.device), dim=1)
            shuffled = th.gather(bootstrap, 1, order)
            nll_sum, n_batches = 0.0, 0
            for start in range(0, n_train, self.batch_size):
                idx = shuffled[:, start : start + self.batch_size]
                nll_sum += self._train_step(train_x[idx], train_y[idx])
                n_batches += 1
            train_nll = nll_sum / n_batches
            epoch += 1

            errors = self._holdout_errors(holdout_x, holdout_y)
            improved = (best - errors) / np.maximum(best, 1e-12) > self.improvement_threshold
            for member in np.flatnonzero(improved).tolist():
                best[member] = errors[member]
                best_states[member] = self._member_state(member)
            epochs_since_update = 0 if improved.any() else epochs_since_update + 1
            bar.update(1)
            bar.set_postfix(holdout_mse=float(np.sort(best)[: self.n_elites].mean()), nll=train_nll)
            if epochs_since_update >= self.patience:
                break
        bar.close()
        self.network.eval()

        for member, state in enumerate(best_states):
            self._load_member_state(member, state)
        self.holdout_mse = best
        self.elites = th.as_tensor(np.sort(np.argsort(best)[: self.n_elites]), device=self.device)
        metrics = {
            "holdout_mse": float(best[self.elites.cpu().numpy()].mean()),
            "holdout_mse_per_model": best.tolist(),
            "train_nll": train_nll,
            "epochs": epoch,
            "elites": self.elites.cpu().tolist(),
            "n_train": n_train,
            "n_holdout": n_holdout,
        }
        if logger is not None:
            for key in ("holdout_mse", "train_nll", "epochs", "n_train"):
                logger.record(f"model/{key}", metrics[key])
        if self.verbose >= 1:
            print(
                f"Ensemble fit: {epoch} epochs on {n_train} transitions, elite holdout MSE {metrics['holdout_mse']:.5f}, "
                f"elites {metrics['elites']}"
            )
        return metrics

    # ------------------------------------------------------------------ inference

    @th.no_grad()
    def predict(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        deterministic: bool = False,
        generator: th.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Predict the next observation, reward and epistemic uncertainty of a batch of transitions.

        :param obs: observations, shape (n, obs_dim) or (obs_dim,).
        :param actions: actions, shape (n, action_dim) or (action_dim,).
        :param deterministic: ``True`` returns the mean over elites of their means; ``False`` draws one elite per
            row uniformly at random and samples from its Gaussian (MBPO / MOPO rollouts).
        :param generator: torch generator for the random elite and the Gaussian noise (default: the ensemble's).
        :return: ``next_obs`` (n, obs_dim) float32, ``rewards`` (n,) float32 and ``uncertainty`` (n,) float32,
            ``u = max_i ||sigma_i(s, a)||_2`` over elites, the norm taken over all obs_dim + 1 outputs (A.4), with
            ``sigma_i`` as chosen by the ``uncertainty`` argument.
        """
        single = np.ndim(obs) == 1
        outputs = self.predict_together([(np.atleast_2d(obs), np.atleast_2d(actions), generator)], deterministic)[0]
        if single:
            return outputs[0][0], outputs[1][0], outputs[2][0]
        return outputs

    @th.no_grad()
    def predict_together(
        self,
        batches: Sequence[tuple[np.ndarray, np.ndarray, th.Generator | None]],
        deterministic: bool = False,
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """
        :meth:`predict` of several batches with one pass of the network over all their rows.

        Each batch draws its elites and noise from its own generator, in the order and amounts :meth:`predict` draws
        them for that batch alone, so a batch's prediction is the one it would get alone up to the rounding of the
        larger matrix products. Many small batches (the rollouts of several learners) pay the network's fixed cost
        of a pass once.

        :param batches: per batch, ``(obs (n_b, obs_dim), actions (n_b, action_dim), generator or None)``.
        :param deterministic: as in :meth:`predict`, for every batch.
        :return: per batch, :meth:`predict`'s ``(next_obs, rewards, uncertainty)``.
        """
        inputs = [self._input_tensors(obs, actions) for obs, actions, _ in batches]
        obs_t = th.cat([obs for obs, _ in inputs])
        actions_t = th.cat([actions for _, actions in inputs])
        step = self.predict_batch_size
        parts = [self._elite_outputs(obs_t[i : i + step], actions_t[i : i + step]) for i in range(0, obs_t.shape[0], step)]
        mean, std = th.cat([part[0] for part in parts], dim=1), th.cat([part[1] for part in parts], dim=1)
        predictions, offset = [], 0
        for (obs, _), (_, _, generator) in zip(inputs, batches):
            generator = self.generator if generator is None else generator
            # Sampled chunk by chunk, as predict draws a batch's elites and noise alone.
            rows = [slice(i, min(i + step, obs.shape[0])) for i in range(0, obs.shape[0], step)]
            chunks = [
                self._sampled_outputs(
                    obs[part],
                    mean[:, offset + part.start : offset + part.stop],
                    std[:, offset + part.start : offset + part.stop],
                    deterministic,
                    generator,
                )
                for part in rows
            ]
            offset += obs.shape[0]
            predictions.append(tuple(th.cat([chunk[k] for chunk in chunks]).cpu().numpy() for k in range(3)))
        return predictions  # type: ignore[return-value]

    def _input_tensors(self, obs: np.ndarray, actions: np.ndarray) -> tuple[th.Tensor, th.Tensor]:
        """A batch as float32 tensors on the ensemble's device, with a clear error for wrong shapes."""
        obs_t = th.as_tensor(obs, dtype=th.float32, device=self.device)
        actions_t = th.as_tensor(actions, dtype=th.float32, device=self.device)
        if (
            obs_t.ndim != 2
            or actions_t.ndim != 2
            or obs_t.shape[1] != self.obs_dim
            or actions_t.shape[1] != self.action_dim
            or obs_t.shape[0] != actions_t.shape[0]
        ):
            raise ValueError(
                f"predict expects obs (n, {self.obs_dim}) and actions (n, {self.action_dim}), "
                f"got {tuple(obs_t.shape)} and {tuple(actions_t.shape)}"
            )
        return obs_t, actions_t

    def uncertainty_of(self, obs: th.Tensor, actions: th.Tensor, differentiable: bool = False) -> th.Tensor:
        """
        The epistemic uncertainty u of a batch of transitions, as :meth:`predict` measures it, without sampling.

        :param obs: observations, tensor (n, obs_dim).
        :param actions: env-unit actions, tensor (n, action_dim).
        :param differentiable: keep the graph, so that u can be differentiated with respect to ``actions`` (an actor
            that avoids what the model is unsure of); the model's own parameters get gradients too, which nothing
            steps.
        :return: u, tensor (n,) on the ensemble's device.
        """
        with th.set_grad_enabled(differentiable and th.is_grad_enabled()):
            obs, actions = obs.to(self.device, th.float32), actions.to(self.device, th.float32)
            step = self.predict_batch_size
            chunks = (self._elite_outputs(obs[i : i + step], actions[i : i + step]) for i in range(0, obs.shape[0], step))
            return th.cat([self._uncertainty(mean, std) for mean, std in chunks])

    def _elite_outputs(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The elites' means and stds of the (normalized-input) model outputs, each (n_elites, n, obs_dim + 1)."""
        x = self._normalize(th.cat([obs, actions], dim=1))
        mean, logvar = self.network(x.unsqueeze(0).expand(self.n_elites, -1, -1), self.elites)
        return mean, th.exp(0.5 * logvar)

    def _sampled_outputs(
        self, obs: th.Tensor, mean: th.Tensor, std: th.Tensor, deterministic: bool, generator: th.Generator
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Next observations, rewards and uncertainties (n, ...) of rows whose elite means and stds are given."""
        uncertainty = self._uncertainty(mean, std)
        if deterministic:
            output = mean.mean(dim=0)
        else:
            rows = th.arange(obs.shape[0], device=self.device)
            member = th.randint(self.n_elites, (obs.shape[0],), generator=generator, device=self.device)
            noise = th.randn(mean.shape[1:], generator=generator, device=self.device)
            output = mean[member, rows] + std[member, rows] * noise
        return obs + output[:, :-1], output[:, -1], uncertainty

    def _uncertainty(self, mean: th.Tensor, std: th.Tensor) -> th.Tensor:
        """Per-row uncertainty from elite means and stds of shape (n_elites, n, obs_dim + 1); returns (n,)."""
        if self.uncertainty == "aleatoric":
            return std.norm(dim=-1).amax(dim=0)
        deviation = mean - mean.mean(dim=0)
        if self.uncertainty == "disagreement":
            return deviation.norm(dim=-1).amax(dim=0)
        return (std.pow(2) + deviation.pow(2)).sum(dim=-1).sqrt().amax(dim=0)

    @th.no_grad()
    def evaluate(self, dataset: Any) -> dict[str, Any]:
        """
        Mean squared error of the deterministic (elite-mean) prediction on a dataset.

        :return: ``mse`` over all outputs, ``obs_mse`` (next-observation part), ``reward_mse`` and
            ``mse_per_model`` (n_models,) for each member's own mean prediction.
        """
        obs, actions, rewards, next_obs = _as_transition_arrays(dataset)
        pred_obs, pred_rewards, _ = self.predict(obs, actions, deterministic=True)
        obs_err = (pred_obs - next_obs) ** 2
        reward_err = (pred_rewards - rewards) ** 2
        inputs = th.as_tensor(np.concatenate([obs, actions], axis=1), device=self.device)
        targets = th.as_tensor(np.concatenate([next_obs - obs, rewards[:, None]], axis=1), device=self.device)
        return {
            "mse": float(np.concatenate([obs_err, reward_err[:, None]], axis=1).mean()),
            "obs_mse": float(obs_err.mean()),
            "reward_mse": float(reward_err.mean()),
            "mse_per_model": self._holdout_errors(inputs, targets).tolist(),
        }

    # ------------------------------------------------------------------ persistence

    def _constructor_kwargs(self) -> dict[str, Any]:
        return {
            "n_models": self.n_models,
            "n_elites": self.n_elites,
            "hidden_sizes": list(self.hidden_sizes),
            "weight_decays": list(self.weight_decays),
            "learning_rate": self.learning_rate,
            "batch_size": self.batch_size,
            "holdout_ratio": self.holdout_ratio,
            "max_holdout": self.max_holdout,
            "patience": self.patience,
            "improvement_threshold": self.improvement_threshold,
            "logvar_bound_coef": self.logvar_bound_coef,
            "predict_batch_size": self.predict_batch_size,
            "uncertainty": self.uncertainty,
            "seed": self.seed,
            "verbose": self.verbose,
        }

    def save(self, path: str | os.PathLike | BinaryIO) -> None:
        """
        Write the ensemble (configuration, spaces, weights, optimizer, normalizer, elites) to one file, atomically
        (or into an open binary file object).

        The file holds only tensors and plain Python values, so :meth:`load` reads it with ``weights_only=True``.
        """
        state = {
            "format": "sb3_hip3.ProbabilisticEnsemble/1",
            "kwargs": self._constructor_kwargs(),
            "spaces": {
                name: {"low": th.as_tensor(space.low), "high": th.as_tensor(space.high), "dtype": str(space.dtype)}
                for name, space in (("observation", self.observation_space), ("action", self.action_space))
            },
            "network": self.network.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "input_mean": self.input_mean,
            "input_std": self.input_std,
            "normalizer_fitted": self.normalizer_fitted,
            "elites": self.elites,
            "holdout_mse": th.as_tensor(self.holdout_mse),
            "generator": self.generator.get_state(),
            "generator_device": self.device.type,
            # Splits and bootstraps of later fits continue the saved stream instead of repeating the first fit's.
            "rng_state": json.dumps(self.rng.bit_generator.state),
        }
        if not isinstance(path, (str, os.PathLike)):
            th.save(state, path)
            return
        with atomic_path(path) as tmp:
            th.save(state, tmp)

    @classmethod
    def load(cls, path: str | os.PathLike | BinaryIO, device: th.device | str = "auto") -> "ProbabilisticEnsemble":
        """
        Load an ensemble written by :meth:`save`; predictions are identical to the saved one's.

        :raises ValueError: if the file is not an ensemble saved by this class (corrupted or another format).
        """
        try:
            source = os.fspath(path) if isinstance(path, (str, os.PathLike)) else path
            state = th.load(source, map_location="cpu", weights_only=True)
            if not isinstance(state, dict) or state.get("format") != "sb3_hip3.ProbabilisticEnsemble/1":
                raise ValueError("missing format tag")
        except (RuntimeError, EOFError, ValueError, OSError, pickle.UnpicklingError) as error:
            if isinstance(error, FileNotFoundError):
                raise
            raise ValueError(f"{path} is not a ProbabilisticEnsemble file written by save(): {error}") from error
        space_args = state["spaces"]
        observation_space, action_space = (
            spaces.Box(
                low=space_args[name]["low"].numpy(), high=space_args[name]["high"].numpy(), dtype=space_args[name]["dtype"]
            )
            for name in ("observation", "action")
        )
        ensemble = cls(observation_space, action_space, device=device, **state["kwargs"])
        ensemble.network.load_state_dict(state["network"])
        ensemble.optimizer.load_state_dict(state["optimizer"])
        ensemble.input_mean = state["input_mean"].to(ensemble.device)
        ensemble.input_std = state["input_std"].to(ensemble.device)
        ensemble.normalizer_fitted = bool(state["normalizer_fitted"])
        ensemble.elites = state["elites"].to(ensemble.device)
        ensemble.holdout_mse = state["holdout_mse"].numpy()
        if ensemble.device.type == state.get("generator_device", "cpu"):
            ensemble.generator.set_state(state["generator"].to("cpu"))
        if "rng_state" in state:
            ensemble.rng.bit_generator.state = json.loads(state["rng_state"])
        ensemble.network.eval()
        return ensemble


def copy_ensemble(ensemble: ProbabilisticEnsemble) -> ProbabilisticEnsemble:
    """An independent copy (weights, optimizer, normalizer, elites and random streams), by a save/load round trip."""
    buffer = io.BytesIO()
    ensemble.save(buffer)
    buffer.seek(0)
    return ProbabilisticEnsemble.load(buffer, device=ensemble.device)
