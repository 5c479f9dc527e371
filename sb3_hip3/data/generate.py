"""
Generate offline datasets with D4RL's recipe, SB3's SAC being the behaviour policy.

One SAC training run per ``(env_id, seed)`` serves ``medium``, ``medium-replay`` and ``expert``: it is evaluated
every ``eval_freq`` steps, its state at the first evaluation reaching the medium target is kept (actor and replay
buffer), and the same run continues to the expert target (or the ``expert_steps`` budget). The run is
checkpointed every ``checkpoint_freq`` steps and at the medium stop under ``cache_dir/behaviour/<env_id>-seed<seed>/``;
an interrupted run resumes from its last checkpoint. Every checkpoint is a restart point (env reset, generators
reseeded from the step), in a run straight through as in a resumed one, so both give identical data.
"""

import copy
import json
import shutil
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv
from tqdm.auto import tqdm

from sb3_hip3.common.families import env_family
from sb3_hip3.common.io import atomic_path, save_atomically, write_text_atomically
from sb3_hip3.common.scores import normalized_score, raw_return
from sb3_hip3.data.dataset import DATASET_KEYS, OfflineDataset
from sb3_hip3.data.loaders import make_env

#: The dataset kinds of D4RL's MuJoCo benchmark that :func:`make_dataset` generates.
DATASET_KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")

#: D4RL normalized score at which SAC training stops for ``medium`` / ``medium-replay``, per env family: the mean
#: episode score of D4RL's ``<family>-medium-v2`` data, about one third of expert return. Approximate values as
#: commonly reported for those datasets (not re-measured here, the files cannot be downloaded on these machines).
MEDIUM_TARGET_SCORES: dict[str, float] = {"hopper": 44.3, "halfcheetah": 40.7, "walker2d": 62.1}

#: D4RL normalized score at which SAC training stops for ``expert``, per env family: the mean episode score of
#: D4RL's ``<family>-expert-v2`` data (approximate, as commonly reported). Training also stops at ``expert_steps``.
EXPERT_TARGET_SCORES: dict[str, float] = {"hopper": 108.5, "halfcheetah": 88.1, "walker2d": 106.9}

# Purposes mixed into the run seed, so that training, evaluation, collection and resumption draw independent streams.
_EVALUATION, _COLLECTION, _RESUMPTION = 1, 2, 3
# SAC arguments make_dataset sets itself.
_RESERVED_SAC_KWARGS = ("policy", "env", "seed", "learning_starts")


def _derived_seed(seed: int, *purpose: int) -> int:
    return int(np.random.SeedSequence([seed, *purpose]).generate_state(1)[0])


def _family_or_none(env_id: str) -> str | None:
    try:
        return env_family(env_id)
    except ValueError:
        return None


def _jsonable(value: Any) -> Any:
    # SAC kwargs may hold classes (activation_fn, optimizer_class): their repr identifies them well enough for a recipe.
    return json.loads(json.dumps(value, sort_keys=True, default=repr))


def _next_multiple(step: int, every: int) -> int:
    return (step // every + 1) * every


def _device(sac_kwargs: dict[str, Any]) -> str:
    return str(sac_kwargs.get("device", "cpu"))


def _new_sac(env: gym.Env | DummyVecEnv, seed: int, sac_kwargs: dict[str, Any], **kwargs: Any) -> SAC:
    """A fresh SAC with default hyper-parameters but ``sac_kwargs``, on the CPU unless they name a device."""
    # A copy, since SB3 writes into the policy_kwargs it is given (use_sde), which would change the recipe.
    sac_kwargs = copy.deepcopy(sac_kwargs)
    return SAC(**{"policy": "MlpPolicy", "env": env, "device": "cpu", "verbose": 0, **sac_kwargs}, seed=seed, **kwargs)


class _ProgressBarCallback(BaseCallback):
    """Advance a tqdm bar by every environment step SAC takes."""

    def __init__(self, bar: Any) -> None:
        super().__init__()
        self.bar = bar

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True


def _rollout(
    model: SAC,
    env: gym.Env,
    seed: int,
    n_steps: int | None = None,
    n_episodes: int | None = None,
    progress_bar: bool = False,
    description: str = "",
) -> tuple[dict[str, np.ndarray], list[float]]:
    """
    Run the policy's stochastic actions in ``env`` for ``n_steps`` steps or ``n_episodes`` complete episodes.

    Every random generator the actor samples from is seeded from ``seed``, so a rollout depends only on the
    policy's weights and the seed.

    :return: the transitions by D4RL key (the last row ends an episode) and the undiscounted returns of the
        episodes that ended (terminated or truncated by the env) during the rollout.
    """
    set_random_seed(seed)
    observation, _ = env.reset(seed=seed)
    rows: dict[str, list[Any]] = {key: [] for key in DATASET_KEYS}
    episode_returns: list[float] = []
    episode_return = 0.0
    with tqdm(total=n_steps, desc=description, disable=not progress_bar, unit="step") as bar:
        while (n_steps is None or len(rows["rewards"]) < n_steps) and (
            n_episodes is None or len(episode_returns) < n_episodes
        ):
            action, _ = model.predict(observation, deterministic=False)
            next_observation, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(
                DATASET_KEYS, (observation, action, reward, next_observation, terminated, truncated and not terminated)
            ):
                rows[key].append(value)
            episode_return += float(reward)
            if terminated or truncated:
                episode_returns.append(episode_return)
                episode_return = 0.0
                observation, _ = env.reset()
            else:
                observation = next_observation
            bar.update()
    arrays = {key: np.asarray(values) for key, values in rows.items()}
    arrays["timeouts"][-1] |= not arrays["terminals"][-1]
    return arrays, episode_returns


def _replay_buffer_transitions(model: SAC) -> OfflineDataset:
    """
    The transitions in SAC's replay buffer, oldest first, actions in env units, flags as the env gave them.

    SB3 stores actions rescaled to [-1, 1] and the true last observation at episode ends; nothing here marks
    the places where consecutive rows are not consecutive steps (see :func:`_end_cut_episodes`).
    """
    buffer = model.replay_buffer
    assert buffer is not None and buffer.next_observations is not None
    if buffer.full:
        order = np.roll(np.arange(buffer.buffer_size), -buffer.pos)
    else:
        order = np.arange(buffer.pos)
    timeouts = buffer.timeouts[order, 0].astype(bool)
    return OfflineDataset(
        observations=buffer.observations[order, 0],
        actions=model.policy.unscale_action(buffer.actions[order, 0]),
        rewards=buffer.rewards[order, 0],
        next_observations=buffer.next_observations[order, 0],
        terminals=buffer.dones[order, 0].astype(bool) & ~timeouts,
        timeouts=timeouts,
    )


def _end_cut_episodes(dataset: OfflineDataset) -> tuple[OfflineDataset, np.ndarray]:
    """
    Mark as timeouts the rows whose next observation is not the following row's observation (the training env
    restarts at every checkpoint, see ``_BehaviourRun._restart_point``), and the last row.

    :return: the marked dataset and, shape ``(N,)``, which rows end an episode the env itself ended.
    """
    env_ends = dataset.terminals | dataset.timeouts
    cut = np.zeros(len(dataset), dtype=bool)
    cut[:-1] = ~env_ends[:-1] & (dataset.next_observations[:-1] != dataset.observations[1:]).any(axis=1)
    cut[-1] = not env_ends[-1]
    arrays = dataset.to_dict()
    arrays["timeouts"] = dataset.timeouts | cut
    return OfflineDataset.from_dict(arrays, metadata=dataset.metadata), env_ends


def _behaviour_stats(returns: np.ndarray | list[float], family: str | None) -> dict[str, Any]:
    """Summary of the complete episodes' undiscounted returns (raw, and D4RL normalized where the family is known)."""
    returns = np.asarray(returns, dtype=np.float64)
    stats: dict[str, Any] = {
        "behaviour_episodes": len(returns),
        "behaviour_return": None,
        "behaviour_return_max": None,
        "behaviour_score": None,
        "behaviour_score_max": None,
    }
    if len(returns):
        stats["behaviour_return"], stats["behaviour_return_max"] = float(returns.mean()), float(returns.max())
        if family is not None:
            scores = np.asarray(normalized_score(family, returns))
            stats["behaviour_score"], stats["behaviour_score_max"] = float(scores.mean()), float(scores.max())
    return stats


class _BehaviourRun:
    """
    The SAC training run behind the medium, medium-replay and expert data of one ``(env_id, seed)``.

    Its folder holds ``progress.json`` (steps done, evaluations, medium / expert stops), the latest
    ``checkpoint-<steps>/`` (SB3 model and replay buffer), and ``medium_policy.zip``, ``medium_replay.npz`` and
    ``expert_policy.zip`` once those stops are reached. ``progress.json`` is written last: a crash at any point
    leaves the previous consistent state.
    """

    def __init__(
        self,
        run_dir: Path,
        env_id: str,
        seed: int,
        recipe: dict[str, Any],
        sac_kwargs: dict[str, Any],
        progress_bar: bool,
        verbose: int,
    ) -> None:
        self.run_dir = run_dir
        self.env_id = env_id
        self.seed = seed
        self.recipe = recipe
        self.sac_kwargs = sac_kwargs
        self.progress_bar = progress_bar
        self.verbose = verbose
        self.family = _family_or_none(env_id)
        progress_path = run_dir / "progress.json"
        if progress_path.is_file():
            self.progress = json.loads(progress_path.read_text())
            if self.progress["recipe"] != recipe:
                differing = sorted(key for key in recipe if self.progress["recipe"].get(key) != recipe[key])
                raise ValueError(
                    f"{run_dir} holds a behaviour run made with other parameters ({', '.join(differing)}): use another "
                    "cache_dir, the same parameters, or delete that folder"
                )
        else:
            self.progress = {
                "env_id": env_id,
                "seed": seed,
                "recipe": recipe,
                "sb3_version": stable_baselines3.__version__,
                "steps_done": 0,
                "checkpoint": None,
                "checkpoint_step": 0,
                "evaluations": [],
                "medium": None,
                "expert": None,
            }

    def stop(self, stage: str) -> dict[str, Any] | None:
        """The record of the ``"medium"`` or ``"expert"`` stop (step, mean_return, score ...), if reached."""
        return self.progress[stage]

    def policy_path(self, stage: str) -> Path:
        return self.run_dir / f"{stage}_policy.zip"

    @property
    def medium_replay_path(self) -> Path:
        return self.run_dir / "medium_replay.npz"

    def train(self, stage: str, budget: int) -> None:
        """
        Train until the ``stage`` (``"medium"`` or ``"expert"``) stop exists, resuming from the last checkpoint.

        :param budget: total SAC steps the run may reach; at the budget an ``"expert"`` stop is recorded with the
            policy of that moment (``reached_target=False``), and a later call with a larger budget trains on.
        :raises RuntimeError: if the medium target is not reached within the budget.
        """
        expert = self.progress["expert"]
        if stage == "expert" and expert is not None and not expert["reached_target"] and expert["step"] < budget:
            self.progress["expert"] = None
        if self.progress[stage] is None and (self.progress["steps_done"] < budget or stage == "expert"):
            self._train(stage, budget)
        if self.progress[stage] is None:
            best = max(self.progress["evaluations"], key=lambda evaluation: evaluation["mean_return"], default=None)
            raise RuntimeError(
                f"SAC on {self.env_id} did not reach the medium target return {self.recipe['target_return']:.1f} within "
                f"{budget} steps (best evaluation: {best}); raise expert_steps (with a cache_dir, training goes on from the "
                "last checkpoint)"
            )

    def _train(self, stage: str, budget: int) -> None:
        model = self._load_or_create()
        eval_env = make_env(self.env_id)
        eval_freq, checkpoint_freq = self.recipe["eval_freq"], self.recipe["checkpoint_freq"]
        bar = tqdm(total=budget, initial=model.num_timesteps, desc=f"SAC {self.env_id}", disable=not self.progress_bar)
        callback = _ProgressBarCallback(bar) if self.progress_bar else None
        try:
            while self.progress[stage] is None:
                steps = model.num_timesteps
                if steps < budget:
                    chunk_end = min(_next_multiple(steps, eval_freq), _next_multiple(steps, checkpoint_freq), budget)
                    model.learn(chunk_end - steps, callback=callback, reset_num_timesteps=False)
                    steps = model.num_timesteps
                self.progress["steps_done"] = max(self.progress["steps_done"], steps)
                at_budget = steps >= budget
                medium_reached = self.progress["medium"] is not None
                evaluation = self._evaluate(model, eval_env) if steps % eval_freq == 0 else None
                if evaluation is not None:
                    self._record_stops(model, evaluation)
                if at_budget and stage == "expert" and self.progress["expert"] is None:
                    evaluation = evaluation or self._evaluate(model, eval_env)
                    self._record_stop("expert", model, evaluation, reached_target=False, budget=budget)
                if steps % checkpoint_freq == 0 or (self.progress["medium"] is not None and not medium_reached):
                    self._checkpoint(model)
                self._save_progress()
                if at_budget:
                    break
        finally:
            bar.close()
            eval_env.close()
            training_env = model.get_env()
            if training_env is not None:
                training_env.close()

    def _load_or_create(self) -> SAC:
        env = DummyVecEnv([lambda: Monitor(make_env(self.env_id))])
        checkpoint = self.progress["checkpoint"]
        if checkpoint is None:
            self.progress["evaluations"] = []
            return _new_sac(env, self.seed, self.sac_kwargs, learning_starts=self.recipe["learning_starts"])
        model = SAC.load(self.run_dir / checkpoint / "model.zip", env=env, device=_device(self.sac_kwargs))
        model.load_replay_buffer(self.run_dir / checkpoint / "replay_buffer.pkl")
        if model.num_timesteps != self.progress["checkpoint_step"]:
            raise RuntimeError(
                f"{self.run_dir / checkpoint}: the model has {model.num_timesteps} steps, progress.json says "
                f"{self.progress['checkpoint_step']}"
            )
        # Evaluations after the checkpoint are made again as training repeats those steps.
        self.progress["evaluations"] = [
            evaluation for evaluation in self.progress["evaluations"] if evaluation["step"] <= model.num_timesteps
        ]
        self._restart_point(model)
        if self.verbose >= 1:
            tqdm.write(f"Resuming SAC on {self.env_id} (seed {self.seed}) from the checkpoint at step {model.num_timesteps}")
        return model

    def _restart_point(self, model: SAC) -> None:
        """
        Make the run go on from a checkpoint the way a resumed run does: from an env reset (``SAC.load`` cannot
        restore the env's state) with generators seeded from the step. So a run interrupted and resumed, or
        split between calls (medium, then expert), gives the same data as one run straight through.
        """
        env = model.get_env()
        assert env is not None
        model.set_env(env, force_reset=True)
        model.set_random_seed(_derived_seed(self.seed, _RESUMPTION, model.num_timesteps))

    def _evaluate(self, model: SAC, eval_env: gym.Env) -> dict[str, Any]:
        _, returns = _rollout(
            model,
            eval_env,
            seed=_derived_seed(self.seed, _EVALUATION, model.num_timesteps),
            n_episodes=self.recipe["n_eval_episodes"],
        )
        mean_return = float(np.mean(returns))
        evaluation = {
            "step": model.num_timesteps,
            "mean_return": mean_return,
            "std_return": float(np.std(returns)),
            "score": None if self.family is None else float(normalized_score(self.family, mean_return)),
        }
        self.progress["evaluations"].append(evaluation)
        if self.verbose >= 1:
            score = "" if evaluation["score"] is None else f", D4RL normalized score {evaluation['score']:.1f}"
            tqdm.write(f"SAC on {self.env_id} at step {model.num_timesteps}: mean return {mean_return:.1f}{score}")
        return evaluation

    def _record_stops(self, model: SAC, evaluation: dict[str, Any]) -> None:
        for stage, target_key in (("medium", "target_return"), ("expert", "expert_target_return")):
            target = self.recipe[target_key]
            if self.progress[stage] is None and target is not None and evaluation["mean_return"] >= target:
                self._record_stop(stage, model, evaluation, reached_target=True)

    def _record_stop(self, stage: str, model: SAC, evaluation: dict[str, Any], reached_target: bool, **extra: Any) -> None:
        save_atomically(model, self.policy_path(stage))
        if stage == "medium":
            _replay_buffer_transitions(model).save(self.medium_replay_path)
        self.progress[stage] = {**evaluation, "reached_target": reached_target, **extra}
        if self.verbose >= 1:
            tqdm.write(f"SAC on {self.env_id}: {stage} stop at step {evaluation['step']} (target reached: {reached_target})")

    def _checkpoint(self, model: SAC) -> None:
        name = f"checkpoint-{model.num_timesteps}"
        folder = self.run_dir / name
        save_atomically(model, folder / "model.zip")
        with atomic_path(folder / "replay_buffer.pkl") as tmp:
            model.save_replay_buffer(tmp)
        self.progress["checkpoint"] = name
        self.progress["checkpoint_step"] = model.num_timesteps
        self._save_progress()
        for old in self.run_dir.glob("checkpoint-*"):
            if old.name != name:
                shutil.rmtree(old)
        self._restart_point(model)

    def _save_progress(self) -> None:
        # Written after the files it names, so that it always describes a consistent state of the folder.
        write_text_atomically(self.run_dir / "progress.json", json.dumps(self.progress, indent=1))


class _DatasetMaker:
    """Build (or read from the cache) the datasets of one ``(env_id, seed)``, sharing one behaviour run between kinds."""

    def __init__(
        self,
        env_id: str,
        seed: int,
        cache_dir: Path | None,
        run_dir: Path,
        run_recipe: dict[str, Any],
        expert_steps: int,
        sac_kwargs: dict[str, Any],
        progress_bar: bool,
        verbose: int,
    ) -> None:
        self.env_id = env_id
        self.seed = seed
        self.cache_dir = cache_dir
        self.run_dir = run_dir
        self.run_recipe = run_recipe
        self.expert_steps = expert_steps
        self.sac_kwargs = sac_kwargs
        self.progress_bar = progress_bar
        self.verbose = verbose
        self.family = _family_or_none(env_id)
        self._run: _BehaviourRun | None = None

    @property
    def run(self) -> _BehaviourRun:
        if self._run is None:
            self._run = _BehaviourRun(
                self.run_dir,
                self.env_id,
                self.seed,
                self.run_recipe,
                self.sac_kwargs,
                self.progress_bar,
                self.verbose,
            )
        return self._run

    def recipe(self, kind: str) -> dict[str, Any]:
        """The parameters the data of ``kind`` depends on; a cached file made with others is rebuilt."""
        if kind == "random":
            return {"sac_kwargs": self.run_recipe["sac_kwargs"]}
        if kind in ("medium", "medium-replay"):
            return dict(self.run_recipe)
        return {**self.run_recipe, "expert_steps": self.expert_steps}

    def cache_path(self, kind: str, size: int | None) -> Path | None:
        if self.cache_dir is None:
            return None
        return (
            self.cache_dir / f"{self.env_id.replace('/', '_')}-{kind}-{'full' if size is None else size}-seed{self.seed}.npz"
        )

    def get(self, kind: str, size: int | None) -> OfflineDataset:
        path = self.cache_path(kind, size)
        if path is not None and path.is_file():
            cached = OfflineDataset.load(path)
            if cached.metadata.get("recipe") == self.recipe(kind):
                if self.verbose >= 1:
                    tqdm.write(f"Loaded the cached dataset {path}")
                return cached
            warnings.warn(f"{path} was made with other parameters; rebuilding it")
        builder = {
            "random": self._random,
            "medium": self._medium,
            "medium-replay": self._medium_replay,
            "expert": self._expert,
            "medium-expert": self._medium_expert,
        }[kind]
        dataset = builder(size)
        if path is not None:
            dataset.save(path)
        return dataset

    def _metadata(self, kind: str, size: int | None, dataset: OfflineDataset, **info: Any) -> dict[str, Any]:
        return {
            "env_id": self.env_id,
            # The datasets in shared/datasets name the env "env"; both keys keep old and new readers working.
            "env": self.env_id,
            "kind": kind,
            "seed": self.seed,
            "size": size,
            "transitions": len(dataset),
            "episodes": dataset.n_episodes,
            **info,
            "sb3_version": stable_baselines3.__version__,
            "recipe": self.recipe(kind),
        }

    def _collect(self, model: SAC, kind: str, size: int, **info: Any) -> OfflineDataset:
        env = make_env(self.env_id)
        try:
            arrays, returns = _rollout(
                model,
                env,
                seed=_derived_seed(self.seed, _COLLECTION, DATASET_KINDS.index(kind)),
                n_steps=size,
                progress_bar=self.progress_bar,
                description=f"{self.env_id} {kind} data",
            )
        finally:
            env.close()
        dataset = OfflineDataset.from_dict(arrays)
        dataset.metadata = self._metadata(kind, size, dataset, **_behaviour_stats(returns, self.family), **info)
        return dataset

    def _stop_info(self, stage: str) -> dict[str, Any]:
        stop = self.run.stop(stage)
        assert stop is not None
        return {
            "stop_step": stop["step"],
            "policy_return": stop["mean_return"],
            "policy_score": stop["score"],
            "reached_target": stop["reached_target"],
        }

    def _random(self, size: int | None) -> OfflineDataset:
        assert size is not None
        env = make_env(self.env_id)
        try:
            model = _new_sac(env, self.seed, self.sac_kwargs)
        finally:
            env.close()
        return self._collect(model, "random", size, maker="SB3 SAC, untrained actor, stochastic actions")

    def _medium(self, size: int | None) -> OfflineDataset:
        assert size is not None
        self.run.train("medium", self.expert_steps)
        model = SAC.load(self.run.policy_path("medium"), device=_device(self.sac_kwargs))
        info = self._stop_info("medium")
        return self._collect(model, "medium", size, maker="SB3 SAC medium actor, stochastic actions", **info)

    def _medium_replay(self, size: int | None) -> OfflineDataset:
        self.run.train("medium", self.expert_steps)
        replay, env_ends = _end_cut_episodes(OfflineDataset.load(self.run.medium_replay_path))
        start = 0 if size is None else max(0, len(replay) - size)
        dataset = replay.subset(slice(start, None))
        # An episode counts for the behaviour statistics only if the env both started and ended it inside the data.
        complete = env_ends[start:][dataset.episode_ends()]
        if start > 0 and not replay.episode_ends()[start - 1]:
            complete[0] = False
        returns = dataset.episode_returns()[complete]
        dataset.metadata = self._metadata(
            "medium-replay",
            size,
            dataset,
            **_behaviour_stats(returns, self.family),
            **self._stop_info("medium"),
            replay_transitions=len(replay),
            maker="SB3 SAC replay buffer until the medium stop",
        )
        return dataset

    def _expert(self, size: int | None) -> OfflineDataset:
        assert size is not None
        self.run.train("expert", self.expert_steps)
        model = SAC.load(self.run.policy_path("expert"), device=_device(self.sac_kwargs))
        info = self._stop_info("expert")
        return self._collect(model, "expert", size, maker="SB3 SAC expert actor, stochastic actions", **info)

    def _medium_expert(self, size: int | None) -> OfflineDataset:
        medium, expert = self.get("medium", size), self.get("expert", size)
        dataset = medium.concatenate(expert)
        # Collected data has only complete episodes but possibly the last one.
        returns = [part.episode_returns()[: part.metadata["behaviour_episodes"]] for part in (medium, expert)]
        stats = _behaviour_stats(np.concatenate(returns), self.family)
        dataset.metadata = self._metadata(
            "medium-expert",
            size,
            dataset,
            **stats,
            medium_stop_step=medium.metadata["stop_step"],
            expert_stop_step=expert.metadata["stop_step"],
            parts={"medium": medium.metadata, "expert": expert.metadata},
            maker="medium data followed by as much expert data",
        )
        return dataset


@contextmanager
def _run_folder(cache_dir: Path | None, env_id: str, seed: int) -> Iterator[Path]:
    """The behaviour run's folder: in the cache, or a temporary one (no resumption) without a cache."""
    if cache_dir is not None:
        yield cache_dir / "behaviour" / f"{env_id.replace('/', '_')}-seed{seed}"
        return
    with tempfile.TemporaryDirectory(prefix="sb3_hip3-behaviour-") as folder:
        yield Path(folder)


def make_dataset(
    env_id: str,
    kind: str,
    size: int | None,
    seed: int = 0,
    cache_dir: str | Path | None = None,
    *,
    target_return: float | None = None,
    expert_target_return: float | None = None,
    expert_steps: int = 1_000_000,
    eval_freq: int = 10_000,
    n_eval_episodes: int = 5,
    learning_starts: int = 10_000,
    checkpoint_freq: int = 50_000,
    sac_kwargs: dict[str, Any] | None = None,
    n_threads: int = 1,
    progress_bar: bool = False,
    verbose: int = 0,
) -> OfflineDataset:
    """
    Generate an offline dataset of a gymnasium Box env with D4RL's recipe, SB3's SAC being the behaviour policy.

    - ``random``: ``size`` steps of an untrained SAC actor (initialised from ``seed``), stochastic actions.
    - ``medium``: SAC (default hyper-parameters but ``learning_starts``) is evaluated every ``eval_freq`` steps
      on ``n_eval_episodes`` stochastic episodes and stopped at the first evaluation whose mean return reaches
      the medium target; then ``size`` steps of that actor, stochastic actions.
    - ``medium-replay``: that run's replay buffer from step 0 to the medium stop, as D4RL keeps it. With a
      ``size`` smaller than the buffer, only its last ``size`` transitions are kept (what a replay buffer of
      that capacity would hold at the stop); ``size=None`` keeps it whole.
    - ``expert``: the same run continued to the expert target, or to ``expert_steps`` steps in all if the
      target is not reached first (the policy of that moment then); ``size`` steps of that actor.
    - ``medium-expert``: the ``medium`` data of ``size`` steps followed by the ``expert`` data of ``size``
      steps (``2 * size`` transitions), as D4RL's medium-expert is medium plus as much expert data.

    Episodes end at true terminations (``terminals``) and at time limits (``timeouts``); the last transition
    ends one (a timeout unless terminal). Everything is seeded from ``seed``: the same arguments give
    identical arrays, whether the training run went straight through, was interrupted and resumed, or was
    split between calls (medium first, expert later), because every checkpoint is a restart point (an env
    reset, as a resumption needs, and generators reseeded from the step); ``checkpoint_freq`` is thus part
    of the recipe. A run continued with a larger ``expert_steps`` also matches one given that budget at once.

    :param env_id: gymnasium id of an env with Box observation and action spaces.
    :param kind: one of :data:`DATASET_KINDS`.
    :param size: number of transitions (per part for ``medium-expert``); ``None`` only for ``medium-replay``.
    :param seed: seed of everything: SAC's initialisation and training, evaluations and collection.
    :param cache_dir: folder of the cache, ``<env_id>-<kind>-<size>-seed<seed>.npz`` (``/`` in the id becomes
        ``_``, ``size`` is ``full`` for ``None``), read instead of generating when it was made with the same
        parameters; and of the behaviour runs' checkpoints, ``behaviour/<env_id>-seed<seed>/``.
        ``None``: no cache, the run lives in a temporary folder for this call only.
    :param target_return: undiscounted return that stops training for ``medium`` / ``medium-replay``; by
        default the return of :data:`MEDIUM_TARGET_SCORES` for the env's family (required for other envs).
    :param expert_target_return: return that stops training for ``expert``; by default that of
        :data:`EXPERT_TARGET_SCORES` for the env's family, for other envs none (train for ``expert_steps``).
    :param expert_steps: SAC steps the run may take in all, for the expert stop and the medium search alike.
    :param eval_freq: SAC steps between evaluations of the behaviour policy.
    :param n_eval_episodes: stochastic episodes per evaluation.
    :param learning_starts: SAC's ``learning_starts`` (uniformly random actions before it).
    :param checkpoint_freq: SAC steps between checkpoints of the run (model, replay buffer, progress.json), which
        are also restart points of its env.
    :param sac_kwargs: further arguments of ``stable_baselines3.SAC`` (``device`` defaults to ``"cpu"``).
    :param n_threads: torch threads while generating (restored afterwards).
    :param progress_bar: show tqdm bars for training and collection.
    :param verbose: 1 to print evaluations, stops, resumptions and cache hits.
    :return: the dataset; its ``metadata`` records env_id, kind, seed, size, the behaviour policy's returns and
        D4RL normalized scores over the data's complete episodes (``behaviour_*``), ``stop_step`` and the
        stopping evaluation (``policy_return`` / ``policy_score``) for trained policies, the SB3 version and
        the recipe.
    :raises ValueError: for an unknown env id or kind, a non-Box env, bad sizes, a missing target for an
        env outside the known families, or a cached run made with other parameters.
    :raises RuntimeError: if SAC does not reach the medium target within ``expert_steps``.
    """
    if kind not in DATASET_KINDS:
        raise ValueError(f"Unknown dataset kind {kind!r}: expected one of {', '.join(DATASET_KINDS)}")
    if size is None and kind != "medium-replay":
        raise ValueError(f"size=None (the whole replay buffer) is only valid for 'medium-replay', not {kind!r}")
    for name, value in (
        ("size", 1 if size is None else size),
        ("expert_steps", expert_steps),
        ("eval_freq", eval_freq),
        ("n_eval_episodes", n_eval_episodes),
        ("checkpoint_freq", checkpoint_freq),
        ("n_threads", n_threads),
    ):
        if value < 1:
            raise ValueError(f"{name} must be positive, got {value}")
    sac_kwargs = copy.deepcopy(sac_kwargs or {})
    reserved = [key for key in _RESERVED_SAC_KWARGS if key in sac_kwargs]
    if reserved or sac_kwargs.get("optimize_memory_usage"):
        raise ValueError(
            f"sac_kwargs may not set {reserved or ['optimize_memory_usage']}: make_dataset sets the policy, env, seed and "
            "learning_starts itself, and needs the replay buffer's next observations"
        )
    env = make_env(env_id)
    env.close()
    if not isinstance(env.observation_space, spaces.Box) or not isinstance(env.action_space, spaces.Box):
        raise ValueError(
            f"{env_id} must have Box observation and action spaces, got {env.observation_space}, {env.action_space}"
        )

    family = _family_or_none(env_id)
    if target_return is None and family is not None:
        target_return = float(raw_return(family, MEDIUM_TARGET_SCORES[family]))
    if expert_target_return is None and family is not None:
        expert_target_return = float(raw_return(family, EXPERT_TARGET_SCORES[family]))
    if target_return is None and kind in ("medium", "medium-replay", "medium-expert"):
        raise ValueError(f"{env_id} is outside the known env families: pass target_return= (a raw return) for {kind!r}")
    run_recipe = {
        "learning_starts": learning_starts,
        "eval_freq": eval_freq,
        "n_eval_episodes": n_eval_episodes,
        # Checkpoints are restart points of the run (see _BehaviourRun._restart_point), so they shape the data.
        "checkpoint_freq": checkpoint_freq,
        "target_return": target_return,
        "expert_target_return": expert_target_return,
        "sac_kwargs": _jsonable(sac_kwargs),
    }
    cache = None if cache_dir is None else Path(cache_dir)
    threads = torch.get_num_threads()
    torch.set_num_threads(n_threads)
    try:
        with _run_folder(cache, env_id, seed) as run_dir:
            maker = _DatasetMaker(env_id, seed, cache, run_dir, run_recipe, expert_steps, sac_kwargs, progress_bar, verbose)
            return maker.get(kind, size)
    finally:
        torch.set_num_threads(threads)
