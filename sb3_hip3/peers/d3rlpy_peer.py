"""
d3rlpy 2.8's Cal-QL and IQL as offline-to-online peers, run in a virtual environment of their own.

d3rlpy pins ``gymnasium==1.0.0`` and requires the old ``gym``, so it cannot share sb3_hip3's environment.
:func:`ensure_d3rlpy_venv` builds a separate venv once (``torch==2.13.0``, the CPU wheel, first; then d3rlpy and the
same MuJoCo release as here) and :func:`run_d3rlpy` runs ``d3rlpy_worker.py`` with its python in a subprocess. The
worker reads our ``.npz`` dataset and writes the evaluation CSV (``online_steps,return,return_std,normalized_score``)
that :func:`run_d3rlpy` returns as records, the same records as ``EvaluationCallback``'s.
"""

import contextlib
import csv
import fcntl
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from sb3_hip3.common.evaluation import evaluation_seed

#: The algorithms the worker runs (benchmark methods ``d3rlpy_calql`` and ``d3rlpy_iql``).
D3RLPY_ALGOS = ("calql", "iql")
D3RLPY_REQUIREMENT = "d3rlpy==2.8.*"
#: Installed first and kept: the CPU wheel. d3rlpy 2.8 asks for ``torch>=2.5.0``; an unpinned torch pulls GBs of CUDA.
TORCH_REQUIREMENT = "torch==2.13.0"
#: The worker script, run by the venv's python.
WORKER_PATH = Path(__file__).resolve().with_name("d3rlpy_worker.py")
#: Environment variable naming the venv folder (default ``~/.cache/sb3_hip3/d3rlpy-venv``).
VENV_PATH_VARIABLE = "SB3_HIP3_D3RLPY_VENV"
#: The evaluation CSV's columns, in order (``sb3_hip3.common.evaluation.EVALUATION_COLUMNS``).
RECORD_COLUMNS = ("online_steps", "return", "return_std", "normalized_score")

_MARKER = "sb3_hip3-ready.json"
_LOG_TAIL_CHARS = 4000


def default_venv_path() -> Path:
    """``$SB3_HIP3_D3RLPY_VENV`` if set, else ``~/.cache/sb3_hip3/d3rlpy-venv``."""
    configured = os.environ.get(VENV_PATH_VARIABLE)
    return Path(configured) if configured else Path.home() / ".cache" / "sb3_hip3" / "d3rlpy-venv"


def venv_requirements() -> list[str]:
    """
    What the venv gets: torch (the pinned CPU wheel), d3rlpy 2.8, gymnasium's MuJoCo extra and MuJoCo itself.

    gymnasium's version is d3rlpy's pin (1.0.0), whose MuJoCo envs also need ``imageio``, hence the extra. MuJoCo is
    pinned to the version installed here, so the peers simulate with the same MuJoCo as sb3_hip3's methods.
    """
    try:
        mujoco_requirement = f"mujoco=={metadata.version('mujoco')}"
    except metadata.PackageNotFoundError:
        mujoco_requirement = "mujoco"
    return [TORCH_REQUIREMENT, D3RLPY_REQUIREMENT, "gymnasium[mujoco]", mujoco_requirement]


def _venv_python(path: Path) -> Path:
    return path / "bin" / "python"


def _read_marker(path: Path) -> dict[str, Any] | None:
    try:
        with open(path / _MARKER) as file:
            return json.load(file)
    except (OSError, json.JSONDecodeError):
        return None


def d3rlpy_venv_ready(path: str | os.PathLike | None = None) -> bool:
    """Whether the venv at ``path`` (default: :func:`default_venv_path`) is complete and has today's requirements."""
    venv = Path(path if path is not None else default_venv_path()).expanduser()
    marker = _read_marker(venv)
    return marker is not None and marker.get("requirements") == venv_requirements() and _venv_python(venv).exists()


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as file:
        fcntl.flock(file, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(file, fcntl.LOCK_UN)


def _tail(path: Path, n_chars: int = _LOG_TAIL_CHARS) -> str:
    try:
        with open(path, errors="replace") as file:
            text = file.read()
    except OSError:
        return "(no log)"
    return text[-n_chars:]


def _run_logged(command: Sequence[str | os.PathLike], log_path: Path, what: str) -> None:
    with open(log_path, "a") as log:
        log.write(f"$ {' '.join(map(str, command))}\n")
        log.flush()
        result = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"{what} failed (exit code {result.returncode}); end of {log_path}:\n{_tail(log_path)}")


def ensure_d3rlpy_venv(path: str | os.PathLike | None = None) -> str:
    """
    Return the python of a venv holding d3rlpy 2.8, building the venv first if it is missing or outdated.

    The venv is built once: under a file lock (parallel benchmark jobs wait for one build), in a temporary folder
    next to ``path`` that is renamed to ``path`` only when complete, with a marker file recording the requirements.
    Building needs the package index and takes about 1.3 GB of disk (torch's CPU wheel 0.75 GB; d3rlpy, gym,
    gymnasium 1.0.0, scikit-learn, scipy, h5py, MuJoCo).

    :param path: the venv folder; default :func:`default_venv_path`.
    :return: the path of the venv's python executable.
    :raises RuntimeError: if creating the venv or installing into it fails, with the end of the build log.
    """
    venv = Path(path if path is not None else default_venv_path()).expanduser().resolve()
    if d3rlpy_venv_ready(venv):
        return str(_venv_python(venv))
    with _file_lock(venv.parent / f".{venv.name}.lock"):
        if d3rlpy_venv_ready(venv):  # built by another process while this one waited
            return str(_venv_python(venv))
        build = Path(tempfile.mkdtemp(prefix=f".{venv.name}-build-", dir=venv.parent))
        try:
            build.chmod(0o755)  # mkdtemp's 0o700 is for a temporary folder, not for the venv it becomes
            log_path = build / "build.log"
            python = _venv_python(build)
            _run_logged([sys.executable, "-m", "venv", build], log_path, "Creating the d3rlpy venv")
            pip: list[str | os.PathLike] = [python, "-m", "pip", "install", "--disable-pip-version-check"]
            _run_logged([*pip, TORCH_REQUIREMENT], log_path, f"Installing {TORCH_REQUIREMENT}")
            _run_logged([*pip, *venv_requirements()], log_path, f"Installing {D3RLPY_REQUIREMENT}")
            versions = build / "versions.json"
            check = (
                "import json, sys, d3rlpy, gymnasium, gymnasium.envs.mujoco.hopper_v4, mujoco, torch; "
                "json.dump({'d3rlpy': d3rlpy.__version__, 'torch': torch.__version__, "
                "'gymnasium': gymnasium.__version__, 'mujoco': mujoco.__version__}, open(sys.argv[1], 'w'))"
            )
            _run_logged([python, "-c", check, versions], log_path, "Importing d3rlpy in the new venv")
            with open(versions) as file:
                marker = {"requirements": venv_requirements(), "versions": json.load(file)}
            with open(build / _MARKER, "w") as file:
                json.dump(marker, file, indent=2)
            # A venv's python finds its prefix from its own path, so the renamed venv works (only the console
            # scripts' shebangs keep the temporary path; nothing here runs them).
            if venv.exists():
                stale = Path(tempfile.mkdtemp(prefix=f".{venv.name}-stale-", dir=venv.parent))
                os.replace(venv, stale / venv.name)
                shutil.rmtree(stale, ignore_errors=True)
            os.replace(build, venv)
        finally:
            shutil.rmtree(build, ignore_errors=True)
    return str(_venv_python(venv))


def read_records(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The evaluation records of a worker's CSV: ``online_steps`` an int, the other columns floats."""
    with open(path, newline="") as file:
        reader = csv.DictReader(file)
        if tuple(reader.fieldnames or ()) != RECORD_COLUMNS:
            raise ValueError(f"{path}: expected the columns {','.join(RECORD_COLUMNS)}, got {reader.fieldnames}")
        return [{key: int(row[key]) if key == "online_steps" else float(row[key]) for key in RECORD_COLUMNS} for row in reader]


def run_d3rlpy(
    algo: str,
    dataset_path: str | os.PathLike,
    env_id: str,
    task_env_id: str,
    offline_steps: int,
    online_steps: int,
    eval_freq: int,
    n_eval_episodes: int,
    seed: int,
    out_csv: str | os.PathLike,
    python: str | os.PathLike | None = None,
    timeout: float | None = None,
    updates_per_step: int = 1,
    hidden_sizes: Sequence[int] | None = None,
) -> list[dict[str, Any]]:
    """
    Train d3rlpy's Cal-QL or IQL offline on a dataset, fine-tune it online on a task env, return its learning curve.

    Runs ``d3rlpy_worker.py`` with the venv's python (one torch thread). Its output goes to ``out_csv`` with the
    suffix ``.log``, its d3rlpy logs (and the trained models) to ``d3rlpy_logs/`` beside ``out_csv``.

    :param algo: ``"calql"`` or ``"iql"``.
    :param dataset_path: our ``.npz`` dataset (``OfflineDataset.save``).
    :param env_id: the env the data comes from (``"Hopper-v4"``); the normalized score refers to its family.
    :param task_env_id: the env fine-tuned and evaluated on: ``env_id`` or its novel task (``"HopperNovel-v4"``).
    :param offline_steps: gradient updates on the dataset before the online stage (at least 1).
    :param online_steps: real env steps of the online stage.
    :param eval_freq: online steps between evaluations; evaluations also run before the first and after the last step.
    :param n_eval_episodes: deterministic episodes per evaluation on ``task_env_id``.
    :param seed: seeds d3rlpy, numpy, torch and the envs.
    :param out_csv: the evaluation CSV to write (replaced atomically after each evaluation).
    :param python: the python to run the worker with; default :func:`ensure_d3rlpy_venv`'s.
    :param timeout: seconds after which the worker is killed (default: none).
    :param updates_per_step: gradient updates per online env step (d3rlpy's ``n_updates``).
    :param hidden_sizes: hidden layer sizes of every network; default d3rlpy's MuJoCo settings (256, 256).
    :return: the records ``{"online_steps", "return", "return_std", "normalized_score"}``, in step order.
    :raises ValueError: for an unknown ``algo`` or a non-positive budget.
    :raises RuntimeError: if the worker fails, times out or writes an incomplete CSV, with the end of its log.
    """
    if algo not in D3RLPY_ALGOS:
        raise ValueError(f"Unknown d3rlpy algorithm {algo!r}: expected one of {', '.join(D3RLPY_ALGOS)}")
    budgets = {"offline_steps": offline_steps, "online_steps": online_steps, "eval_freq": eval_freq}
    budgets.update(n_eval_episodes=n_eval_episodes, updates_per_step=updates_per_step)
    for name, value in budgets.items():
        if value < 1:
            raise ValueError(f"{name} must be at least 1, got {value}")
    python = python if python is not None else ensure_d3rlpy_venv()
    out_csv = Path(out_csv)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    out_csv.unlink(missing_ok=True)  # a stale CSV must not pass for this run's
    log_path = out_csv.with_suffix(".log")
    command = [
        str(python),
        "-I",  # isolated: no PYTHONPATH, user site or script folder, so nothing of this environment leaks in
        str(WORKER_PATH),
        *("--algo", algo, "--dataset", str(Path(dataset_path).resolve())),
        *("--env-id", env_id, "--task-env-id", task_env_id),
        *("--offline-steps", str(offline_steps), "--online-steps", str(online_steps)),
        *("--eval-freq", str(eval_freq), "--n-eval-episodes", str(n_eval_episodes), "--seed", str(seed)),
        *("--eval-seed", str(evaluation_seed(seed))),
        *("--updates-per-step", str(updates_per_step), "--out-csv", str(out_csv.resolve())),
        *("--log-dir", str((out_csv.parent / "d3rlpy_logs").resolve())),
    ]
    if hidden_sizes is not None:
        command += ["--hidden-sizes", *map(str, hidden_sizes)]
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with open(log_path, "w") as log:
        log.write(f"$ {' '.join(command)}\n")
        log.flush()
        try:
            result = subprocess.run(
                command, stdout=log, stderr=subprocess.STDOUT, env=environment, timeout=timeout, check=False
            )
        except subprocess.TimeoutExpired:
            message = f"d3rlpy {algo} worker timed out after {timeout} s; end of {log_path}:\n{_tail(log_path)}"
            raise RuntimeError(message) from None
    if result.returncode != 0:
        raise RuntimeError(
            f"d3rlpy {algo} worker failed (exit code {result.returncode}); end of {log_path}:\n{_tail(log_path)}"
        )
    records = read_records(out_csv) if out_csv.exists() else []
    if not records or records[-1]["online_steps"] != online_steps:
        last = records[-1]["online_steps"] if records else None
        raise RuntimeError(
            f"d3rlpy {algo} worker exited without the final evaluation (last online_steps {last}, expected "
            f"{online_steps}); end of {log_path}:\n{_tail(log_path)}"
        )
    return records
