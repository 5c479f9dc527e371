"""
One reference vector's share of HiP3's offline stage (Algorithm 1, lines 6-12), as an independent, resumable job.

A job trains one MOSAIC policy on the model env: ``n_global_blocks`` blocks of ``block_steps`` steps toward v
(line 7), then ``n_local_blocks`` blocks toward v+ and ``n_local_blocks`` toward v- (lines 8-11), the same policy
continuing throughout (warm start). After every neighbourhood block the policy is snapshotted into
``<job_dir>/snapshots/`` together with its (J_r, J_u) measured by model rollouts (line 12). After every block the
job writes a checkpoint and ``progress.json``, which names the checkpoint, so that one atomic write commits a block:
a job started again resumes after its last finished block, and no finished block or snapshot is ever redone. The
MOSAIC replay buffer (model rollouts, cheap to regenerate) is not kept: a resumed job refills it with
``learning_starts`` steps before its next block, which then trains as many updates as without the stop. So a
resumed job is the same algorithm, not the same random draws (the buffer, the generators): an uninterrupted job
reproduces its pool bit for bit, a resumed one does not (measured: midi Hopper random seed 0, resumed twice, real
returns 36-1,015 against 18-998 uninterrupted; ``benchmarks/results/mini/FINDINGS.md``).
"""

import contextlib
import copy
import inspect
import json
import os
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger, make_output_format

from sb3_hip3.common.behaviour_cloning import behaviour_clone
from sb3_hip3.common.io import save_atomically, write_text_atomically
from sb3_hip3.dynamics.ensemble import ProbabilisticEnsemble
from sb3_hip3.dynamics.model_env import ModelEnvVecEnv, RewardFn, step_model_envs
from sb3_hip3.dynamics.rollouts import model_rollout_objectives
from sb3_hip3.mosaic import MOSAIC
from sb3_hip3.mosaic.lockstep import LockstepMOSAIC

PROGRESS_FILE = "progress.json"


@dataclass
class ReferenceVectorJob:
    """
    Everything a worker process needs to run one reference vector (it must pickle for a process pool).

    :param index: i, the reference vector's index.
    :param reference_vector: v_i; ``plus`` / ``minus`` are v_i+ and v_i- of the neighbourhood search.
    :param job_dir: the job's folder (checkpoint, progress, snapshots, logs).
    :param ensemble_path: a saved :class:`ProbabilisticEnsemble`.
    :param start_states_path: ``.npy`` of model-rollout start states (the dataset's observations), (N, obs_dim).
    :param env_id: gymnasium id of the task (termination function).
    :param mosaic_kwargs: MOSAIC's constructor arguments (reward bounds, kappa, psi, network sizes, ...); ``kappa``
        also scores every snapshot's J_u. Another ``algorithm`` takes those its signature names.
    :param algorithm: the learner the job trains: MOSAIC toward the reference vectors (Alg. 1), or another SB3
        off-policy algorithm on the model env's reward (the linear-scalarization baseline's SAC); the reference vectors
        are then unused, the budget and snapshots the same.
    :param reward_fn: the model env's reward for the learner (``None``: ``r_hat``; the LS pool's
        :class:`~sb3_hip3.dynamics.model_env.UncertaintyPenalty`).
    :param bc_steps: line 6's initialization: 0 keeps SB3's; n > 0 first fits the new policy's actor to the
        dataset's actions by ``n`` steps of behaviour cloning (:func:`~sb3_hip3.common.behaviour_cloning.behaviour_clone`,
        MOSAIC's batch size and learning rate).
    :param actions_path: with ``bc_steps``, ``.npy`` of the dataset's actions in the env's units, row for row with
        the start states.
    :param snapshot_averaging: rate in [0, 1] of a Polyak average of the actor's weights, updated after every actor
        step (:class:`ActorAverage`), that the snapshots hold and are scored with in place of the last weights; the
        training goes on from the last ones. 0: the snapshots are the last weights (Alg. 1 line 12).
    :param start_path: line 6's initialization from a trained learner: the SB3 zip (of ``algorithm``) the job's
        learner starts from, its weights, critics, temperature, optimizer states and update count; its replay buffer
        is refilled with ``learning_starts`` fresh model steps, as a resumed job's. ``None``: a new learner.
    :param start_blocks: the blocks the learner at ``start_path`` was trained (recorded with the job, so that a run
        folder with another start is refused); 0 without a start.
    """

    index: int
    reference_vector: tuple[float, float]
    plus: tuple[float, float]
    minus: tuple[float, float]
    job_dir: str
    ensemble_path: str
    start_states_path: str
    env_id: str
    n_global_blocks: int
    n_local_blocks: int
    block_steps: int
    rollout_length: int
    rollout_batch_size: int
    n_model_eval_rollouts: int
    model_eval_horizon: int
    mosaic_kwargs: dict[str, Any] = field(default_factory=dict)
    algorithm: type[SAC] = MOSAIC
    reward_fn: RewardFn | None = None
    bc_steps: int = 0
    actions_path: str | None = None
    snapshot_averaging: float = 0.0
    start_path: str | None = None
    start_blocks: int = 0
    log_formats: tuple[str, ...] = ("csv",)
    seed: int | None = None
    device: str = "auto"
    n_threads: int = 1

    def plan(self) -> list[tuple[str, int, tuple[float, float]]]:
        """The job's blocks in order: (phase, index within the phase, reference vector)."""
        blocks = [("global", j, self.reference_vector) for j in range(self.n_global_blocks)]
        blocks += [("plus", j, self.plus) for j in range(self.n_local_blocks)]
        blocks += [("minus", j, self.minus) for j in range(self.n_local_blocks)]
        return blocks


def read_progress(job_dir: str) -> dict[str, Any]:
    """The job's progress: ``{"blocks_done": int, "snapshots": [records]}`` (nothing done if absent)."""
    path = os.path.join(job_dir, PROGRESS_FILE)
    if not os.path.exists(path):
        return {"blocks_done": 0, "snapshots": []}
    with open(path) as file:
        return json.load(file)


def job_logger(log_dir: str, formats: Sequence[str], resumed: bool) -> Logger:
    """
    The SB3 logger of a reference-vector job, writing ``formats`` into ``log_dir``.

    SB3's file formats open their files for writing, so a resumed job would erase the logs of the blocks it already
    trained: a resumed job writes beside them instead, with the suffix ``-1``, ``-2``, ... of the first resume not yet
    on disk (``progress.csv``, then ``progress-1.csv``, ...). Concatenated in that order they are the job's whole log;
    a block trained but not committed before a stop appears twice (keep the last row of each ``train/n_updates``).
    """
    os.makedirs(log_dir, exist_ok=True)
    suffix = ""
    if resumed:
        existing = set(os.listdir(log_dir))
        resume = 1
        while any(name.split(".")[0] == f"{stem}-{resume}" for name in existing for stem in ("progress", "log")):
            resume += 1
        suffix = f"-{resume}"
    return Logger(folder=log_dir, output_formats=[make_output_format(f, log_dir, suffix) for f in formats])


def read_job_log(log_dir: str) -> pd.DataFrame:
    """
    A reference-vector job's whole CSV log (see :func:`job_logger`): ``progress.csv`` and the files of its resumes in
    order, one row per logged block, the last of any rows with the same ``train/n_updates``.

    :raises FileNotFoundError: if ``log_dir`` holds no ``progress.csv``.
    """
    first = os.path.join(log_dir, "progress.csv")
    if not os.path.exists(first):
        raise FileNotFoundError(f"No progress.csv in {log_dir}: the job has not logged a block (or logs no 'csv')")
    resumes = sorted(
        (int(match.group(1)), match.group(0))
        for match in (re.fullmatch(r"progress-(\d+)\.csv", name) for name in os.listdir(log_dir))
        if match is not None
    )
    paths = [first, *(os.path.join(log_dir, name) for _, name in resumes)]
    # A run stopped before its first block's end leaves an empty file (SB3 writes the header with the first row).
    parts = [pd.read_csv(path) for path in paths if os.path.getsize(path) > 0]
    if not parts:
        return pd.DataFrame()
    log = pd.concat(parts, ignore_index=True)
    if "train/n_updates" in log:
        log = log.drop_duplicates("train/n_updates", keep="last").reset_index(drop=True)
    return log


def run_reference_vector_job(job: ReferenceVectorJob) -> list[dict[str, Any]]:
    """
    Run (or resume) one job to its end.

    :return: the snapshot records, in order: name, path of the SB3 zip, objectives (J_r, J_u), reference vector,
        step (MOSAIC gradient steps) and phase.
    """
    th.set_num_threads(job.n_threads)
    progress = read_progress(job.job_dir)
    if progress["blocks_done"] >= len(job.plan()):
        # Finished: nothing to load, and the job's logs stay as they are (SB3's CSV logger would truncate them).
        return _records(job, progress)
    run = _OpenJob(job, progress)
    for block in range(progress["blocks_done"], len(job.plan())):
        run.train_block_alone(block)
    return _records(job, progress)


def run_reference_vector_jobs_in_lockstep(
    jobs: list[ReferenceVectorJob], n_threads: int = 1, on_block: Callable[[], None] | None = None
) -> list[dict[str, Any]]:
    """
    Run (or resume) MOSAIC jobs of the same plan together: block by block, every job's policy trained by one
    :class:`~sb3_hip3.mosaic.lockstep.LockstepMOSAIC` (one batched network, each job keeping its own env, buffer,
    reference vector and stage), every job's block committed as :func:`run_reference_vector_job` commits it.

    Jobs an interruption left a block behind the others first catch up alone, so the lockstep always starts from
    jobs at the same block (and the same optimizer step).

    :param jobs: jobs of one plan (blocks and their steps), MOSAIC learners.
    :param n_threads: torch threads of this process (the batched network is one process's work).
    :param on_block: called after every committed block (a progress bar's update).
    :return: every job's snapshot records, job after job.
    """
    if any(not issubclass(job.algorithm, MOSAIC) for job in jobs):
        raise ValueError("only MOSAIC jobs train in lockstep; run the others with run_reference_vector_job")
    if any(job.snapshot_averaging > 0 for job in jobs):
        raise ValueError("snapshot_averaging follows each job's own actor steps, which lockstep training does not take")
    plans = {(len(job.plan()), job.block_steps * job.rollout_batch_size) for job in jobs}
    if len(plans) > 1:
        raise ValueError(f"lockstep jobs need one plan (blocks, steps per block), got {sorted(plans)}")
    progresses = [read_progress(job.job_dir) for job in jobs]
    threads = th.get_num_threads()
    th.set_num_threads(n_threads)
    try:
        ahead = max(progress["blocks_done"] for progress in progresses)
        if ahead < len(jobs[0].plan()):
            # One world model for every job's envs: their rollouts step through it together.
            paths = {job.ensemble_path for job in jobs}
            ensembles = {path: ProbabilisticEnsemble.load(path, device=jobs[0].device) for path in paths}
            runs = [_OpenJob(job, progress, ensembles[job.ensemble_path]) for job, progress in zip(jobs, progresses)]
            for run, progress in zip(runs, progresses):
                for block in range(progress["blocks_done"], ahead):
                    run.train_block_alone(block)
                    if on_block is not None:
                        on_block()
            for block in range(ahead, len(jobs[0].plan())):
                for run in runs:
                    run.start_block(block)
                envs = [run.model.env for run in runs]
                one_model = all(isinstance(env, ModelEnvVecEnv) and env.ensemble is runs[0].ensemble for env in envs)
                lockstep = LockstepMOSAIC([run.model for run in runs], step_envs=step_model_envs if one_model else None)  # type: ignore[misc]
                lockstep.learn(runs[0].block_timesteps, reset_num_timesteps=False)
                for run in runs:
                    run.finish_block(block)
                if on_block is not None:
                    on_block()
    finally:
        th.set_num_threads(threads)
    return [record for job, progress in zip(jobs, progresses) for record in _records(job, progress)]


class _OpenJob:
    """
    A job's model, envs and progress, ready to train its next block; ``finish_block`` commits one.

    :param job: the job.
    :param progress: its progress (:func:`read_progress`), updated in place as blocks finish.
    :param ensemble: the job's world model, already loaded (jobs in lockstep share one); ``None``: load it.
    """

    def __init__(
        self, job: ReferenceVectorJob, progress: dict[str, Any], ensemble: ProbabilisticEnsemble | None = None
    ) -> None:
        self.job, self.progress = job, progress
        os.makedirs(os.path.join(job.job_dir, "snapshots"), exist_ok=True)
        if ensemble is None:
            ensemble = ProbabilisticEnsemble.load(job.ensemble_path, device=job.device)
        start_states = np.load(job.start_states_path)
        seed = job.seed
        self.ensemble = ensemble
        env = ModelEnvVecEnv(
            ensemble, start_states, env_id=job.env_id, horizon=job.rollout_length, n_envs=job.rollout_batch_size, seed=seed
        )
        self.eval_env = ModelEnvVecEnv(
            ensemble,
            start_states,
            env_id=job.env_id,
            horizon=job.model_eval_horizon,
            n_envs=job.n_model_eval_rollouts,
            seed=None if seed is None else seed + 1,
        )
        algorithm = job.algorithm
        env.reward_fn = job.reward_fn
        # A copy: SB3 writes into the policy_kwargs it is given, and the job's own arguments must stay as recorded.
        kwargs = copy.deepcopy(job.mosaic_kwargs)
        if issubclass(algorithm, MOSAIC):
            kwargs["reference_vector"] = job.reference_vector
        else:
            # The job's settings are MOSAIC's (kappa also scores every snapshot's J_u): another learner takes those its
            # constructor's signature names.
            accepted = inspect.signature(algorithm.__init__).parameters
            kwargs = {key: value for key, value in kwargs.items() if key in accepted}
        resumed = progress["blocks_done"] > 0
        if resumed:
            self.model = algorithm.load(os.path.join(job.job_dir, progress["checkpoint"]), env=env, device=job.device)
        elif job.start_path is not None:
            self.model = algorithm.load(job.start_path, env=env, device=job.device)
            # The start's generators stood where its own run left them: this job draws from its own seed.
            if seed is not None:
                self.model.set_random_seed(seed)
        else:
            self.model = algorithm("MlpPolicy", env, seed=seed, device=job.device, **kwargs)
        self.model.set_logger(job_logger(os.path.join(job.job_dir, "logs"), job.log_formats, resumed))
        if not resumed and job.start_path is None and job.bc_steps > 0:
            _clone_behaviour(self.model, job, start_states)
        # Not checkpointed: a resumed job averages from its checkpoint's weights.
        self.average = ActorAverage(self.model.actor, job.snapshot_averaging) if job.snapshot_averaging > 0 else None
        if resumed or job.start_path is not None:
            # The replay buffer is not checkpointed (nor a start's): refill it with learning_starts fresh model
            # steps, outside the next block's budget, so that a resumed block trains as many updates as an
            # uninterrupted one (and jobs resumed at different blocks stand at the same update count, as lockstep
            # training needs).
            refill = job.mosaic_kwargs.get("learning_starts", 100)
            self.model.learning_starts = self.model.num_timesteps + refill
            self.model.learn(refill, reset_num_timesteps=False, log_interval=None)  # type: ignore[arg-type]
        self.block_timesteps = job.block_steps * job.rollout_batch_size

    def start_block(self, block: int) -> None:
        """Point the model at the block's reference vector."""
        _, _, vector = self.job.plan()[block]
        if isinstance(self.model, MOSAIC):
            self.model.reference_vector = np.asarray(vector, dtype=np.float64)

    def train_block_alone(self, block: int) -> None:
        """Train and commit one block with the job's own ``learn``."""
        self.start_block(block)
        self.model.learn(self.block_timesteps, reset_num_timesteps=False, log_interval=None)  # type: ignore[arg-type]
        self.finish_block(block)

    def finish_block(self, block: int) -> None:
        """Dump the block's logs, snapshot a neighbourhood block (line 12) and commit the block."""
        job, model, progress = self.job, self.model, self.progress
        phase, j, vector = job.plan()[block]
        # SB3 would dump its logs every few (here very short) model episodes: once per block instead.
        model.dump_logs()
        if phase != "global":
            name = f"ref{job.index}-{phase}-{j}"
            with contextlib.nullcontext() if self.average is None else self.average.in_place():
                save_atomically(model, os.path.join(job.job_dir, "snapshots", f"{name}.zip"))
                # The same start states and model noise for every snapshot (common random numbers): differences in
                # (J_r, J_u) come from the policies, not from the draw.
                self.eval_env.seed(None if job.seed is None else job.seed + 1)
                objectives = model_rollout_objectives(model, self.eval_env, kappa=job.mosaic_kwargs.get("kappa", 1.5))
            progress["snapshots"].append(
                {
                    "name": name,
                    "path": os.path.join("snapshots", f"{name}.zip"),
                    "objectives": objectives.tolist(),
                    "reference_vector": [float(x) for x in vector],
                    "step": int(model._n_updates),
                    "phase": phase,
                    "index": job.index,
                }
            )
        # A checkpoint per block, named in progress.json: the one atomic write of progress.json commits the block,
        # so an interruption anywhere leaves a consistent (checkpoint, progress) pair and no block is trained twice.
        previous = progress.get("checkpoint")
        progress["checkpoint"] = f"checkpoint-{block + 1}.zip"
        save_atomically(model, os.path.join(job.job_dir, progress["checkpoint"]))
        progress["blocks_done"] = block + 1
        write_text_atomically(os.path.join(job.job_dir, PROGRESS_FILE), json.dumps(progress, indent=2))
        if previous is not None:
            os.remove(os.path.join(job.job_dir, previous))


class ActorAverage:
    """
    A Polyak average of an actor's weights, ``bar_theta <- (1 - rate) bar_theta + rate theta`` after every step of the
    actor's optimizer (a step post-hook), starting from the weights it is made with.

    Why (not in the paper): a reference vector's snapshots 200 model updates apart differ in real return as much as
    the whole pool does (``benchmarks/results/pool_noise.md``), so which policy a snapshot holds is mostly where the
    actor's oscillation stands; the average over its last ~1 / rate steps is what the vector's training converges
    around.

    :param actor: an SB3 actor with its ``optimizer``.
    :param rate: weight of the newest weights, in (0, 1].
    """

    def __init__(self, actor: th.nn.Module, rate: float) -> None:
        if not 0.0 < rate <= 1.0:
            raise ValueError(f"rate must be in (0, 1], got {rate}")
        self.rate = rate
        self.parameters = list(actor.parameters())
        self.average = [parameter.detach().clone() for parameter in self.parameters]
        optimizer: th.optim.Optimizer = actor.optimizer  # type: ignore[assignment]
        self.hook = optimizer.register_step_post_hook(self)

    @th.no_grad()
    def __call__(self, optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        for average, parameter in zip(self.average, self.parameters):
            average.lerp_(parameter, self.rate)

    @contextlib.contextmanager
    def in_place(self) -> Iterator[None]:
        """The actor holds the averaged weights inside the block, its own again after it."""
        with th.no_grad():
            own = [parameter.detach().clone() for parameter in self.parameters]
            for parameter, average in zip(self.parameters, self.average):
                parameter.copy_(average)
        try:
            yield
        finally:
            with th.no_grad():
                for parameter, weights in zip(self.parameters, own):
                    parameter.copy_(weights)


def _clone_behaviour(model: SAC, job: ReferenceVectorJob, observations: np.ndarray) -> None:
    """Line 6 by behaviour cloning: the new policy's actor fitted to the dataset's actions (logged under ``bc/``)."""
    if job.actions_path is None:
        raise ValueError("bc_steps > 0 needs actions_path, the dataset's actions")
    actions = np.load(job.actions_path)
    first, last = behaviour_clone(
        model.actor,
        observations,
        model.policy.scale_action(actions),
        job.bc_steps,
        batch_size=model.batch_size,
        learning_rate=model.lr_schedule(1.0),
        seed=job.seed,
    )
    model.logger.record("bc/mse_first", first)
    model.logger.record("bc/mse_last", last)
    model.logger.record("bc/steps", job.bc_steps)
    model.logger.dump(0)


def finished_start(job: ReferenceVectorJob) -> str:
    """
    The learner a finished job (one trained as a shared start: global blocks only) ends with: its last checkpoint.

    :raises RuntimeError: if the job has not trained all its blocks.
    """
    progress = read_progress(job.job_dir)
    if progress["blocks_done"] < len(job.plan()):
        raise RuntimeError(f"{job.job_dir} has trained {progress['blocks_done']} of its {len(job.plan())} blocks")
    return os.path.join(job.job_dir, progress["checkpoint"])


def _records(job: ReferenceVectorJob, progress: dict[str, Any]) -> list[dict[str, Any]]:
    return [{**record, "path": os.path.join(job.job_dir, record["path"])} for record in progress["snapshots"]]


#: Job fields (of this version or an earlier one) at the value that leaves the job as it was without them, as JSON:
#: a description leaves them out there, so run folders made before a field existed (or after one was retired) still
#: describe the same job. ``penalty_coef``: the LS pool's flag before ``algorithm`` and ``reward_fn``.
_NEUTRAL_FIELDS: dict[str, Any] = {
    "bc_steps": 0,
    "snapshot_averaging": 0.0,
    "start_blocks": 0,
    "algorithm": f"{MOSAIC.__module__}.{MOSAIC.__qualname__}",
    "reward_fn": None,
    "penalty_coef": None,
}
#: Job fields that do not change what a job computes: a folder may move, or a job run on another device.
_RUN_ONLY_FIELDS = (
    "job_dir",
    "ensemble_path",
    "start_states_path",
    "actions_path",
    "start_path",
    "log_formats",
    "device",
    "n_threads",
)


def job_to_dict(job: ReferenceVectorJob) -> dict[str, Any]:
    """
    The settings that decide a job's results, as plain JSON values (classes by their qualified name).

    Written next to the job, so that a run resumed in the same folder can check that it is the same job.
    """
    description = {item.name: getattr(job, item.name) for item in fields(job) if item.name not in _RUN_ONLY_FIELDS}
    return _without_neutral_fields(json.loads(json.dumps(description, default=_json_name)))


def _json_name(value: Any) -> str:
    """A class by its qualified name, anything else (a reward function's instance) by its repr."""
    return f"{value.__module__}.{value.__qualname__}" if isinstance(value, type) else repr(value)


def _without_neutral_fields(description: dict[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in description.items() if key not in _NEUTRAL_FIELDS or value != _NEUTRAL_FIELDS[key]}


def same_job(recorded: dict[str, Any], description: dict[str, Any]) -> bool:
    """Whether a ``job.json`` written by this or an earlier version describes the job of ``description``."""
    return _without_neutral_fields(recorded) == description
