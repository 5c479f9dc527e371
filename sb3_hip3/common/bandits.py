"""
Bandits that pick which pool policy acts at each online step (HiP3 Appendix A.8, Eq. 8-9) and the ablation's
alternatives (Fig. 4): LinUCB, best policy, UCB1, UCB-Tuned and exponential weights; and the bandit over pool policies
kept beside their fine-tuned copies (:class:`PolicyExpansionBandit`).

Every bandit has the same interface, so they are interchangeable in the online loop:
``select(context) -> arm``, ``probabilities(context) -> (n_arms,)`` (or ``(n, n_arms)`` for ``(n, context_dim)``
contexts), ``update(arm, context, reward)`` and ``state_dict()`` / ``load_state_dict(state)``. Only
:class:`LinUCB` uses the context (and :class:`PolicyExpansionBandit` through its policy bandit); the others check its
shape and ignore it.
"""

import copy
import inspect
from abc import ABC, abstractmethod
from typing import Any

import numpy as np


class BaseBandit(ABC):
    """
    Shared interface and input checks of the bandits.

    :param n_arms: number of arms (policies), >= 1.
    :param context_dim: dimension of the contexts (observations), >= 0.
    :param seed: seed of the generator used to break ties and to sample.
    """

    def __init__(self, n_arms: int, context_dim: int, seed: int | None = None) -> None:
        if isinstance(n_arms, bool) or not isinstance(n_arms, int | np.integer) or n_arms < 1:
            raise ValueError(f"n_arms must be a positive integer, got {n_arms!r}")
        if isinstance(context_dim, bool) or not isinstance(context_dim, int | np.integer) or context_dim < 0:
            raise ValueError(f"context_dim must be a non-negative integer, got {context_dim!r}")
        self.n_arms = int(n_arms)
        self.context_dim = int(context_dim)
        self.rng = np.random.default_rng(seed)

    def _check_context(self, context: np.ndarray, allow_batch: bool = False) -> np.ndarray:
        context = np.asarray(context, dtype=np.float64)
        valid = context.shape == (self.context_dim,) or (
            allow_batch and context.ndim == 2 and context.shape[1] == self.context_dim
        )
        if not valid:
            expected = f"({self.context_dim},)" + (f" or (n, {self.context_dim})" if allow_batch else "")
            raise ValueError(f"context must have shape {expected}, got {context.shape}")
        if not np.isfinite(context).all():
            raise ValueError("context contains NaN or infinite values")
        return context

    def _check_arm(self, arm: int) -> int:
        if isinstance(arm, bool) or not isinstance(arm, int | np.integer):
            raise TypeError(f"arm must be an integer, got {arm!r}")
        if not 0 <= arm < self.n_arms:
            raise ValueError(f"arm must be in [0, {self.n_arms}), got {arm}")
        return int(arm)

    def _argmax(self, values: np.ndarray) -> int:
        """Index of the largest value, ties broken uniformly at random."""
        return int(self.rng.choice(np.flatnonzero(values == values.max())))

    def probabilities(self, context: np.ndarray) -> np.ndarray:
        """
        Probability of each arm in the given context(s).

        :param context: (context_dim,) or (n, context_dim).
        :return: (n_arms,) or (n, n_arms); every row sums to 1.
        """
        context = self._check_context(context, allow_batch=True)
        return self._probabilities(np.atleast_2d(context))[0] if context.ndim == 1 else self._probabilities(context)

    @abstractmethod
    def _probabilities(self, contexts: np.ndarray) -> np.ndarray:
        """(n, n_arms) probabilities for checked (n, context_dim) contexts."""

    @abstractmethod
    def select(self, context: np.ndarray) -> int:
        """
        Arm to play in this context.

        :param context: (context_dim,).
        :return: arm index in [0, n_arms).
        """

    def update(self, arm: int, context: np.ndarray, reward: float) -> None:
        """
        Learn from the reward of playing ``arm`` in ``context``.

        :param arm: arm index in [0, n_arms).
        :param context: (context_dim,), the context the arm was selected in.
        :param reward: finite scalar reward.
        """
        arm = self._check_arm(arm)
        context = self._check_context(context)
        reward_array = np.asarray(reward, dtype=np.float64)
        if reward_array.ndim != 0 or not np.isfinite(reward_array):
            raise ValueError(f"reward must be a finite scalar, got {reward!r}")
        self._update(arm, context, float(reward_array))

    @abstractmethod
    def _update(self, arm: int, context: np.ndarray, reward: float) -> None:
        """Update with checked inputs."""

    @abstractmethod
    def _arrays(self) -> dict[str, np.ndarray]:
        """The learned state, as attribute name -> array (the arrays themselves, not copies)."""

    def state_dict(self) -> dict[str, Any]:
        """
        Everything learned so far plus the random generator's state, as plain numpy arrays and python values
        (copies). Hyper-parameters are constructor arguments and are not included.
        """
        return {
            "class": type(self).__name__,
            "n_arms": self.n_arms,
            "context_dim": self.context_dim,
            "rng": copy.deepcopy(self.rng.bit_generator.state),
            **{name: array.copy() for name, array in self._arrays().items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """
        Restore a :meth:`state_dict` taken from a bandit of the same class, arms and context dimension.

        :param state: the dictionary; it is copied, not referenced.
        """
        expected = (type(self).__name__, self.n_arms, self.context_dim)
        found = (state.get("class"), state.get("n_arms"), state.get("context_dim"))
        if found != expected:
            raise ValueError(f"state is for (class, n_arms, context_dim) = {found}, this bandit is {expected}")
        arrays = self._arrays()
        missing = set(arrays) - set(state)
        if missing:
            raise ValueError(f"state lacks {sorted(missing)}")
        loaded = {}
        for name, array in arrays.items():
            value = np.array(state[name], dtype=array.dtype)
            if value.shape != array.shape:
                raise ValueError(f"state[{name!r}] has shape {value.shape}, expected {array.shape}")
            loaded[name] = value
        for name, value in loaded.items():
            setattr(self, name, value)
        self.rng.bit_generator.state = copy.deepcopy(state["rng"])


def _softmax(scores: np.ndarray) -> np.ndarray:
    """Row-wise softmax of (n, k) scores; in a row whose maximum overflowed to +-inf, the arms at it share the mass."""
    top = scores.max(axis=1, keepdims=True)
    overflowed = ~np.isfinite(top[:, 0])
    shifted = scores - np.where(overflowed[:, None], 0.0, top)
    shifted[overflowed] = np.where(scores[overflowed] == top[overflowed], 0.0, -np.inf)
    exponentials = np.exp(shifted)
    return exponentials / exponentials.sum(axis=1, keepdims=True)


class LinUCB(BaseBandit):
    """
    LinUCB (Li et al., 2010; Chu et al., 2011) as HiP3 uses it (Eq. 8-9): per arm a, ``A_a`` (d x d, starts at the
    identity) and ``b_a`` (d, starts at zero), with ``d = context_dim + 1`` because a constant 1 is appended to every
    (normalised) context ``s``. The score of arm a is ``theta_a . s + omega * sqrt(s^T A_a^-1 s)`` with
    ``theta_a = A_a^-1 b_a``; ``probabilities`` is the softmax of the scores and ``select`` their argmax.

    ``update`` adds ``learning_rate * s s^T`` to ``A_a`` and ``learning_rate * r s`` to ``b_a``. This scales the
    sufficient statistics, it is not a moving average: every observation keeps the same weight forever, and only
    the identity prior weighs relatively more. With ``gamma = learning_rate``,
    ``theta_a = (I / gamma + sum s s^T)^-1 sum r s`` is the ridge estimate with penalty ``1 / gamma`` and the bonus is
    ``omega / sqrt(gamma)`` times the usual width ``sqrt(s^T (I / gamma + sum s s^T)^-1 s)``; so ``gamma < 1`` shrinks
    theta more toward zero (the paper's guard against overfitting) and widens the confidence bound.
    ``A_a^-1`` is kept up to date by the Sherman-Morrison formula, O(d^2) per update.

    Context normalisation (``normalize_context``): ``(x - mean) / sqrt(var + 1e-8)``, clipped to
    ``[-clip_context, clip_context]``, with the running mean and (population) variance (Welford) of the contexts passed
    to ``update``. ``update`` normalises its context with the statistics *before* adding it, which are the
    statistics ``select`` used for that same context, so the features credited with the reward are exactly those
    that chose the arm; ``select`` and ``probabilities`` never change the statistics (a heat-map query does not
    perturb the learner). Until two contexts were seen the scale is 1 (only the mean is removed). Clipping bounds
    the features while the variance estimate is still poor, which also keeps the Sherman-Morrison updates well
    conditioned. Earlier updates were made with earlier statistics; the drift is slow once the statistics settle.

    :param n_arms: number of arms (policies).
    :param context_dim: dimension of the raw contexts (observations).
    :param omega: weight of the confidence bonus, >= 0.
    :param learning_rate: gamma of Eq. 9, > 0.
    :param normalize_context: whether to standardise contexts with running statistics.
    :param temperature: softmax temperature of ``probabilities``, > 0; it does not change ``select``.
    :param clip_context: bound on the normalised context's components (only with ``normalize_context``), > 0.
    :param seed: seed for breaking ties between equal scores (e.g. before any update).
    """

    def __init__(
        self,
        n_arms: int,
        context_dim: int,
        omega: float = 1.0,
        learning_rate: float = 1.0,
        normalize_context: bool = True,
        temperature: float = 1.0,
        clip_context: float = 10.0,
        seed: int | None = None,
    ) -> None:
        super().__init__(n_arms, context_dim, seed)
        if not omega >= 0.0:
            raise ValueError(f"omega must be non-negative, got {omega}")
        for name, value in (("learning_rate", learning_rate), ("clip_context", clip_context), ("temperature", temperature)):
            if not value > 0.0:
                raise ValueError(f"{name} must be positive, got {value}")
        self.omega = float(omega)
        self.learning_rate = float(learning_rate)
        self.normalize_context = normalize_context
        self.clip_context = float(clip_context)
        self.temperature = float(temperature)
        self.feature_dim = self.context_dim + 1
        self.A = np.tile(np.eye(self.feature_dim), (self.n_arms, 1, 1))
        self.A_inv = self.A.copy()
        self.b = np.zeros((self.n_arms, self.feature_dim))
        self.context_count = np.zeros(())
        self.context_mean = np.zeros(self.context_dim)
        self.context_m2 = np.zeros(self.context_dim)

    def _arrays(self) -> dict[str, np.ndarray]:
        return {
            "A": self.A,
            "A_inv": self.A_inv,
            "b": self.b,
            "context_count": self.context_count,
            "context_mean": self.context_mean,
            "context_m2": self.context_m2,
        }

    def features(self, contexts: np.ndarray) -> np.ndarray:
        """
        The vectors ``s`` the linear model sees: normalised contexts with the bias term appended.

        :param contexts: (n, context_dim) raw contexts.
        :return: (n, context_dim + 1).
        """
        if self.normalize_context:
            count = float(self.context_count)
            std = np.sqrt(self.context_m2 / count + 1e-8) if count >= 2 else np.ones(self.context_dim)
            contexts = np.clip((contexts - self.context_mean) / std, -self.clip_context, self.clip_context)
        return np.concatenate([contexts, np.ones((len(contexts), 1))], axis=1)

    def scores(self, context: np.ndarray) -> np.ndarray:
        """
        Upper confidence scores ``theta_a . s + omega * sqrt(s^T A_a^-1 s)`` of every arm.

        :param context: (context_dim,) or (n, context_dim) raw context(s).
        :return: (n_arms,) or (n, n_arms).
        """
        context = self._check_context(context, allow_batch=True)
        scores = self._scores(np.atleast_2d(context))
        return scores[0] if context.ndim == 1 else scores

    def _scores(self, contexts: np.ndarray) -> np.ndarray:
        s = self.features(contexts)
        theta = np.einsum("kij,kj->ki", self.A_inv, self.b)
        # Rounding can make the quadratic form of a near-singular direction slightly negative.
        width = np.sqrt(np.maximum(np.einsum("knj,nj->nk", s @ self.A_inv, s), 0.0))
        return s @ theta.T + self.omega * width

    def _probabilities(self, contexts: np.ndarray) -> np.ndarray:
        return _softmax(self._scores(contexts) / self.temperature)

    def select(self, context: np.ndarray) -> int:
        """
        Arm with the highest probability, i.e. the highest score (the softmax is monotone; comparing the scores
        avoids ties that rounding in the softmax would create). Exact ties are broken at random.

        :param context: (context_dim,) raw context.
        """
        context = self._check_context(context)
        return self._argmax(self._scores(context[None])[0])

    def _update(self, arm: int, context: np.ndarray, reward: float) -> None:
        s = self.features(context[None])[0]
        gamma = self.learning_rate
        self.A[arm] += gamma * np.outer(s, s)
        self.b[arm] += gamma * reward * s
        # Sherman-Morrison for A + gamma s s^T; outer(u, u) keeps A_inv exactly symmetric.
        u = self.A_inv[arm] @ s
        self.A_inv[arm] -= (gamma / (1.0 + gamma * (s @ u))) * np.outer(u, u)
        self.context_count += 1.0
        delta = context - self.context_mean
        self.context_mean += delta / self.context_count
        self.context_m2 += delta * (context - self.context_mean)


class _CountingBandit(BaseBandit):
    """
    Context-free bandits built on per-arm pull counts, mean rewards and Welford sums of squared deviations. Each arm
    is played once first (lowest index first); then the arm with the largest :meth:`_index` is played, ties at random.
    ``probabilities`` is the distribution of ``select``: one-hot on the arm it picks, uniform over exact ties.
    """

    def __init__(self, n_arms: int, context_dim: int, seed: int | None = None) -> None:
        super().__init__(n_arms, context_dim, seed)
        self.counts = np.zeros(self.n_arms, dtype=np.int64)
        self.means = np.zeros(self.n_arms)
        self.m2 = np.zeros(self.n_arms)

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"counts": self.counts, "means": self.means, "m2": self.m2}

    @abstractmethod
    def _index(self) -> np.ndarray:
        """(n_arms,) values to maximise once every arm has been played."""

    def _candidates(self) -> np.ndarray:
        untried = np.flatnonzero(self.counts == 0)
        if untried.size > 0:
            return untried[:1]
        index = self._index()
        return np.flatnonzero(index == index.max())

    def _probabilities(self, contexts: np.ndarray) -> np.ndarray:
        probabilities = np.zeros(self.n_arms)
        candidates = self._candidates()
        probabilities[candidates] = 1.0 / candidates.size
        return np.tile(probabilities, (len(contexts), 1))

    def select(self, context: np.ndarray) -> int:
        self._check_context(context)
        return int(self.rng.choice(self._candidates()))

    def _update(self, arm: int, context: np.ndarray, reward: float) -> None:
        self.counts[arm] += 1
        delta = reward - self.means[arm]
        self.means[arm] += delta / self.counts[arm]
        self.m2[arm] += delta * (reward - self.means[arm])


class BestPolicy(_CountingBandit):
    """
    Greedy: after trying each arm once, always the arm with the best mean reward so far.

    :param n_arms: number of arms (policies).
    :param context_dim: dimension of the (ignored) contexts.
    :param seed: seed for breaking ties.
    """

    def _index(self) -> np.ndarray:
        return self.means


class UCB(_CountingBandit):
    """
    UCB1 (Auer et al., 2002): ``mean_a + c * sqrt(2 ln t / n_a)`` with t the total number of pulls.

    :param n_arms: number of arms (policies).
    :param context_dim: dimension of the (ignored) contexts.
    :param c: scale of the exploration bonus, >= 0 (1 is UCB1 for rewards in [0, 1]).
    :param seed: seed for breaking ties.
    """

    def __init__(self, n_arms: int, context_dim: int, c: float = 1.0, seed: int | None = None) -> None:
        super().__init__(n_arms, context_dim, seed)
        if not c >= 0.0:
            raise ValueError(f"c must be non-negative, got {c}")
        self.c = float(c)

    def _index(self) -> np.ndarray:
        return self.means + self.c * np.sqrt(2.0 * np.log(self.counts.sum()) / self.counts)


class UCBTuned(_CountingBandit):
    """
    UCB-Tuned (Auer et al., 2002): ``mean_a + sqrt(ln t / n_a * min(1/4, V_a))`` with
    ``V_a = var_a + sqrt(2 ln t / n_a)`` and ``var_a`` the empirical (population) variance of arm a's rewards.
    The 1/4 bound is the largest variance of a reward in [0, 1], the range the method assumes.

    :param n_arms: number of arms (policies).
    :param context_dim: dimension of the (ignored) contexts.
    :param seed: seed for breaking ties.
    """

    def _index(self) -> np.ndarray:
        log_t = np.log(self.counts.sum())
        variance_bound = self.m2 / self.counts + np.sqrt(2.0 * log_t / self.counts)
        return self.means + np.sqrt(log_t / self.counts * np.minimum(0.25, variance_bound))


class ExpWeight(BaseBandit):
    """
    Exponential weights in the style of EXP3 (Auer et al., 2002): ``p = (1 - mixing) * w / sum(w) + mixing / K``
    and, after a reward r for arm a, ``log w_a += learning_rate * r / p_a`` (importance weighting keeps the reward
    estimate unbiased). ``select`` samples from ``p``. EXP3's analysis assumes rewards in [0, 1]; the mixing keeps
    every ``p_a >= mixing / K`` so the importance weights stay bounded.

    :param n_arms: number of arms (policies).
    :param context_dim: dimension of the (ignored) contexts.
    :param learning_rate: step on the log-weights, > 0.
    :param mixing: weight of the uniform exploration, in [0, 1].
    :param seed: seed for sampling.
    """

    def __init__(
        self, n_arms: int, context_dim: int, learning_rate: float = 0.1, mixing: float = 0.1, seed: int | None = None
    ) -> None:
        super().__init__(n_arms, context_dim, seed)
        if not learning_rate > 0.0:
            raise ValueError(f"learning_rate must be positive, got {learning_rate}")
        if not 0.0 <= mixing <= 1.0:
            raise ValueError(f"mixing must be in [0, 1], got {mixing}")
        self.learning_rate = float(learning_rate)
        self.mixing = float(mixing)
        self.log_weights = np.zeros(self.n_arms)

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"log_weights": self.log_weights}

    def _distribution(self) -> np.ndarray:
        weights = np.exp(self.log_weights - self.log_weights.max())
        return (1.0 - self.mixing) * weights / weights.sum() + self.mixing / self.n_arms

    def _probabilities(self, contexts: np.ndarray) -> np.ndarray:
        return np.tile(self._distribution(), (len(contexts), 1))

    def select(self, context: np.ndarray) -> int:
        self._check_context(context)
        return int(self.rng.choice(self.n_arms, p=self._distribution()))

    def _update(self, arm: int, context: np.ndarray, reward: float) -> None:
        self.log_weights[arm] += self.learning_rate * reward / self._distribution()[arm]
        # Only differences matter; re-centring keeps exp() from overflowing over long runs.
        self.log_weights -= self.log_weights.max()


#: How a :class:`PolicyExpansionBandit` chooses the deployed policy (its ``deploy``).
DEPLOY_CHOICES = ("bandit", "returns")


class PolicyExpansionBandit(BaseBandit):
    """
    The bandit over K pool policies that are each kept as they were and fine-tuned as a copy (policy expansion, PEX):
    2K arms, arm k policy k as kept, arm K + k its copy. ``policy_bandit`` (LinUCB in HiP3) chooses the policy from
    the context, learning from every reward either side of it earns (:meth:`update`); the two sides are not a
    bandit's arms but the pool policy and what fine-tuning has made of it:

    - :meth:`select`, how fine-tuning acts: always the copy, so that it learns from its own actions (measured: a copy
      trained while the kept policy acted never caught up in 10,000 steps; a critic values the actions it never saw).
    - :meth:`probabilities`, how the fine-tuned pool is deployed (``HiP3.predict``, the evaluations): each policy as
      kept until the mean of its copy's last ``window`` episode returns (:meth:`record_return`) is higher than the
      kept policy's. Episode returns, not the held choices' rewards: on a terminating task a policy that speeds up
      and falls earns more per choice than one that stays up (measured: deployed on its per-choice returns, a copy
      scored 6.5 where its kept policy scored 16.7). Windowed, because the copy changes while it trains. Which
      policy is deployed is ``deploy``'s: ``"bandit"``, the policy bandit's choice per state; ``"returns"``, in every
      state the one policy whose deployed side has the highest recent mean episode return (:meth:`best_policy`).
      Why the second: only the copies act online, so the policy bandit learns to choose between kept policies from
      what their copies earned (``benchmarks/results/midi/FINDINGS.md``), while the episode returns rate each side
      on its own evidence.
    - :meth:`policy_probabilities`, the policy bandit's own probabilities over the K policies: who fine-tuning acts
      with (HiP3's model rollouts too), whatever ``deploy`` is.

    One bandit over the 2K arms was measured to fail (``benchmarks/results/switch/pool-arms/``): LinUCB fits a linear
    model per arm on the few contexts each has seen and extrapolates, so two identical arms scored -1.7 and -12.2 at
    the same state.

    :param policy_bandit: the bandit over the K policies (its ``n_arms`` is K).
    :param window: episode returns per side remembered, >= 1.
    :param deploy: which policy deployment acts with: ``"bandit"`` (the policy bandit's choice per state) or
        ``"returns"`` (:meth:`best_policy` in every state).
    """

    def __init__(self, policy_bandit: BaseBandit, window: int = 10, deploy: str = "bandit") -> None:
        # No seed: the policy bandit breaks its own ties, and the side is chosen without any.
        super().__init__(2 * policy_bandit.n_arms, policy_bandit.context_dim)
        if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1:
            raise ValueError(f"window must be a positive integer, got {window!r}")
        if deploy not in DEPLOY_CHOICES:
            raise ValueError(f"deploy must be one of {', '.join(map(repr, DEPLOY_CHOICES))}: got {deploy!r}")
        self.deploy = deploy
        self.policy_bandit = policy_bandit
        self.n_policies = policy_bandit.n_arms
        self.window = int(window)
        #: Each (policy, kept = 0 / copy = 1)'s last ``window`` episode returns, a ring filled in order, and their count.
        self.recent = np.zeros((self.n_policies, 2, self.window))
        self.counts = np.zeros((self.n_policies, 2), dtype=np.int64)

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"recent": self.recent, "counts": self.counts}

    def state_dict(self) -> dict[str, Any]:
        """The two sides' episode returns and the policy bandit's state (``"policy_bandit"``), copies."""
        return {**super().state_dict(), "policy_bandit": self.policy_bandit.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` of a bandit with the same policy bandit class, arms and context dimension."""
        if "policy_bandit" not in state:
            raise ValueError("state lacks ['policy_bandit']")
        super().load_state_dict(state)
        self.policy_bandit.load_state_dict(state["policy_bandit"])

    def record_return(self, arm: int, episode_return: float) -> None:
        """
        An episode's return (over its first steps, the same number of them for both sides) earned by ``arm``.

        :param arm: the kept policy (k) or its copy (K + k).
        :param episode_return: finite, in reward units.
        """
        arm = self._check_arm(arm)
        if not np.isfinite(episode_return):
            raise ValueError(f"episode_return must be finite, got {episode_return!r}")
        policy, side = arm % self.n_policies, arm // self.n_policies
        self.recent[policy, side, self.counts[policy, side] % self.window] = episode_return
        self.counts[policy, side] += 1

    def recent_means(self) -> np.ndarray:
        """(K, 2) mean of each side's last ``window`` episode returns (NaN for a side with none)."""
        filled = np.minimum(self.counts, self.window)
        totals = np.where(np.arange(self.window) < filled[..., None], self.recent, 0.0).sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(filled > 0, totals / filled, np.nan)

    def deployed_sides(self) -> np.ndarray:
        """(K,) the side each policy is deployed as: 1 (the copy) where its recent mean is higher, else 0 (kept)."""
        means = self.recent_means()
        return (np.isfinite(means).all(axis=1) & (means[:, 1] > means[:, 0])).astype(np.int64)

    def best_policy(self) -> int | None:
        """
        The policy whose deployed side (:meth:`deployed_sides`) has the highest recent mean episode return; ties go to
        the lower index (HiP3's arm order is the top-K selection's). None while no side has a return.
        """
        means = self.recent_means()
        deployed = means[np.arange(self.n_policies), self.deployed_sides()]
        if not np.isfinite(deployed).any():
            return None
        return int(np.nanargmax(deployed))

    def policy_probabilities(self, context: np.ndarray) -> np.ndarray:
        """The policy bandit's probabilities over the K policies: (context_dim,) or (n, context_dim) to (K,) or (n, K)."""
        return self.policy_bandit.probabilities(context)

    def _probabilities(self, contexts: np.ndarray) -> np.ndarray:
        best = self.best_policy() if self.deploy == "returns" else None
        if best is None:
            policies = self.policy_bandit._probabilities(contexts)
        else:
            policies = np.zeros((len(contexts), self.n_policies))
            policies[:, best] = 1.0
        copy_deployed = self.deployed_sides().astype(np.float64)
        return np.concatenate([policies * (1.0 - copy_deployed), policies * copy_deployed], axis=1)

    def select(self, context: np.ndarray) -> int:
        return self.policy_bandit.select(context) + self.n_policies

    def _update(self, arm: int, context: np.ndarray, reward: float) -> None:
        self.policy_bandit.update(arm % self.n_policies, context, reward)


BANDITS: dict[str, type[BaseBandit]] = {
    "linucb": LinUCB,
    "best": BestPolicy,
    "ucb": UCB,
    "ucb_tuned": UCBTuned,
    "exp_weight": ExpWeight,
}


def make_bandit(name: str, n_arms: int, context_dim: int, **kwargs: Any) -> BaseBandit:
    """
    Build a bandit by name.

    :param name: a key of :data:`BANDITS` (case-insensitive).
    :param n_arms: number of arms (policies).
    :param context_dim: dimension of the contexts.
    :param kwargs: the bandit's other constructor arguments (e.g. ``omega``, ``learning_rate``, ``seed``).
    """
    try:
        bandit_class = BANDITS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown bandit {name!r}; known bandits: {', '.join(BANDITS)}") from None
    accepted = [key for key in inspect.signature(bandit_class).parameters if key not in ("n_arms", "context_dim")]
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        # Each bandit has its own parameters: LinUCB's omega means nothing to UCB1, so say which ones apply.
        raise ValueError(f"bandit {name!r} takes no argument {', '.join(unknown)}; its arguments are {', '.join(accepted)}")
    return bandit_class(n_arms, context_dim, **kwargs)
