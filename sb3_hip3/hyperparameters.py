"""
rl-zoo-style hyper-parameter files: ``hyperparams/<algo>.yml`` resolved for one env id and one preset.

Layout of a file (the shipped ``hip3.yml``, ``mosaic.yml``, ``sac.yml``, ``mbpo.yml``, ``mopo_mbpo.yml``, ``ls_pool.yml``
and any ``conf_file`` alike)::

    paper: &paper            # Table 6 of the paper; merged into every env block with YAML's ``<<: *paper``
      learning_rate: !!float 3e-4
      ...
    Hopper-v4:               # one block per env id: the paper preset for that env
      <<: *paper
      offline_rollout_length: 5
    smoke:                   # presets: keys that override the env block
      n_timesteps: 300
      HalfCheetah-v4:        # a preset's values for one env: override the preset's own keys on that env
        n_timesteps: 500

Resolving ``(algo, env_id, preset)`` takes the env block (a novel-task id such as ``HopperNovel-v4`` without a block of
its own uses its base env's, ``Hopper-v4``), then, for a preset other than ``paper``, the preset block's keys on top,
then the preset block's sub-block for the env (or its base env), if it has one; the ``paper`` preset is the env block
itself, because the env blocks already are Table 6 with their per-env values. A key of a preset block that looks like
an env id (``<Name>-v<N>``) names such a sub-block; no hyper-parameter's name has that form.
A ``conf_file`` is resolved the same way and overrides the shipped file key by key (it may also define an env the
shipped file lacks); ``overrides`` come last. Each layer's keys are checked against the algorithm's allowed keys.

Where the shipped files are found: ``sb3_hip3/hyperparams/`` inside the installed package (a wheel ships them
there) or, in a source checkout, the repository's top-level ``hyperparams/`` folder next to ``sb3_hip3/``.

The values of the :data:`KWARGS_KEYS` (``policy_kwargs``, ``ensemble_kwargs``, ...) may be strings, as in rl-zoo
(``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"``). rl-zoo ``eval``s them; here they are parsed with
:mod:`ast` instead, accepting only literals, ``dict(...)`` calls and the torch activations of
:data:`ACTIVATION_FUNCTIONS`, so a hyper-parameter file cannot run code.
"""

import ast
import copy
import inspect
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3 import SAC
from torch import nn

from sb3_hip3.baselines import MBPO, LinearScalarizationPool
from sb3_hip3.hip3 import HiP3
from sb3_hip3.mosaic import MOSAIC

#: Presets every shipped file defines. ``paper`` is Table 6 (a baseline's file: its own paper's values); ``midi`` runs in
#: hours, ``mini`` in minutes and ``smoke`` in seconds on 2 CPU cores (see PROTOCOL.md), every file at the budgets of
#: ``hip3.yml``'s preset. These names are reserved: no env block may use them.
PRESETS = ("paper", "midi", "mini", "smoke")

#: Keys whose string values are parsed into dicts.
KWARGS_KEYS = (
    "policy_kwargs",
    "fqe_kwargs",
    "bandit_kwargs",
    "ensemble_kwargs",
    "mosaic_kwargs",
    "model_fit_kwargs",
    "replay_buffer_kwargs",
)

#: ``nn.<name>`` (also written ``th.nn.<name>`` or ``torch.nn.<name>``) accepted inside a kwargs string.
ACTIVATION_FUNCTIONS: dict[str, type[nn.Module]] = {
    cls.__name__: cls
    for cls in (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.SiLU, nn.GELU, nn.Mish, nn.Sigmoid, nn.Softplus, nn.Identity)
}

#: Set by whoever runs the algorithm (rl-zoo passes them as arguments of its own), never by a file.
CALLER_ARGUMENTS = ("self", "env", "seed", "verbose", "device", "tensorboard_log", "_init_setup_model", "kwargs")
#: HiP3's arguments of the same kind: where its files go and how its jobs run.
HIP3_CALLER_ARGUMENTS = ("env_id", "run_dir", "n_jobs", "executor", "log_formats")
#: Keys a face reads around the learner in every file: the online budget and the policy class.
FACE_KEYS = ("n_timesteps", "policy")


def constructor_keys(algorithm: type, *excluded: str) -> tuple[str, ...]:
    """The arguments of ``algorithm``'s constructor a file may set: its signature less :data:`CALLER_ARGUMENTS`."""
    names = inspect.signature(algorithm.__init__).parameters  # type: ignore[misc]
    return tuple(name for name in names if name not in (*CALLER_ARGUMENTS, *excluded))


#: The keys of ``hip3.yml``: HiP3's constructor arguments, read from it, and the faces' keys.
HIP3_KEYS = FACE_KEYS + constructor_keys(HiP3, *HIP3_CALLER_ARGUMENTS)

#: Keys rl-zoo3's ExperimentManager consumes itself instead of passing them to the algorithm.
ZOO_KEYS = (
    "n_timesteps",
    "n_envs",
    "env_kwargs",
    "normalize",
    "env_wrapper",
    "vec_env_wrapper",
    "callback",
    "frame_stack",
    "monitor_kwargs",
    "noise_type",
    "noise_std",
)

#: MOSAIC's constructor arguments, less those its caller sets.
MOSAIC_KEYS = constructor_keys(MOSAIC)

#: Keys of ``mosaic.yml`` that configure the model env MOSAIC learns in, not MOSAIC: the horizon and the number of
#: parallel model rollouts (the model VecEnv's ``n_envs``), and how to fit the ensemble.
MODEL_ENV_KEYS = ("rollout_length", "rollout_batch_size", "ensemble_kwargs")

_SAC_KEYS = constructor_keys(SAC)

#: Keys the training CLI reads itself around the learner: the online budget and the learning-curve evaluations.
RUN_KEYS = ("n_timesteps", "eval_freq", "n_eval_episodes")

#: MBPO's own constructor arguments (``sb3_hip3.baselines.MBPO``), the Dyna loop's settings, less those its caller
#: sets (``env_id``, ``termination_fn``, ``ensemble``).
MBPO_MODEL_KEYS = tuple(key for key in constructor_keys(MBPO, "env_id", "termination_fn", "ensemble") if key not in _SAC_KEYS)

#: MBPO's keys: its own and SAC's, less ``replay_buffer_class`` (MBPO's is always its mixed real / model buffer).
MBPO_KEYS = MBPO_MODEL_KEYS + tuple(key for key in _SAC_KEYS if key != "replay_buffer_class")

#: The offline MOPO stage of MOPO + MBPO: lambda and h (default: ``MOPO_CONFIGS`` for the dataset), the model VecEnv's
#: n_envs, and the number of SAC gradient updates (one per model VecEnv step).
MOPO_OFFLINE_KEYS = ("penalty_coef", "offline_rollout_length", "offline_rollout_batch_size", "offline_updates", "offline_tau")

#: HiP3's keys that only place or constrain MOSAIC's reference vectors. The linear-scalarization pool trains SAC on one
#: penalty per job instead, so it takes ``penalties`` (whose length is the number of jobs) in their place.
REFERENCE_VECTOR_KEYS = ("n_reference_vectors", "tau_a", "tau_b", "epsilon", "constraint_threshold")

#: Allowed keys per algorithm.
ALLOWED_KEYS: dict[str, frozenset[str]] = {
    "hip3": frozenset(HIP3_KEYS),
    # n_envs is rollout_batch_size here.
    "mosaic": frozenset(MOSAIC_KEYS + MODEL_ENV_KEYS + tuple(key for key in ZOO_KEYS if key != "n_envs")),
    "sac": frozenset(_SAC_KEYS + ZOO_KEYS),
    "mbpo": frozenset(MBPO_KEYS + RUN_KEYS),
    "mopo_mbpo": frozenset(MBPO_KEYS + RUN_KEYS + MOPO_OFFLINE_KEYS),
    "ls_pool": frozenset(
        (*constructor_keys(LinearScalarizationPool, "env_id"), *(key for key in HIP3_KEYS if key not in REFERENCE_VECTOR_KEYS))
    ),
}

_NOVEL_ID = re.compile(r"^(?P<name>.+)Novel(?P<version>-v\d+)$")
#: A gymnasium id: how a preset block's per-env sub-block is told from its hyper-parameters.
_ENV_ID = re.compile(r"^[A-Za-z][\w:/.]*-v\d+$")


def default_hyperparams_dir() -> Path:
    """
    The folder of the shipped ``<algo>.yml`` files.

    :return: ``sb3_hip3/hyperparams`` when the package carries it (an installed wheel), else the checkout's
        top-level ``hyperparams/``.
    :raises FileNotFoundError: when neither exists.
    """
    package_dir = Path(__file__).resolve().parent.parent
    candidates = (package_dir / "hyperparams", package_dir.parent / "hyperparams")
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"No hyperparams folder found; looked in {', '.join(map(str, candidates))}")


def base_env_id(env_id: str) -> str | None:
    """
    The original env id of a novel-task id by the naming convention: ``"HopperNovel-v4"`` -> ``"Hopper-v4"``.

    :return: ``None`` for an id that is not a novel-task id.
    """
    match = _NOVEL_ID.match(env_id)
    return None if match is None else match["name"] + match["version"]


#: Parsed files by (path, modification time, size): a benchmark reads the same few files for every job's settings
#: hash, and pure-Python YAML parsing was most of its planning time (profiled on a 16-job smoke plan: 3.8 of 4.7 s).
_PARSED: dict[tuple[str, int, int], dict[str, Any]] = {}


def _read_yaml(path: Path) -> dict[str, Any]:
    status = os.stat(path)
    key = (os.path.abspath(path), status.st_mtime_ns, status.st_size)
    if key not in _PARSED:
        with open(path) as file:
            content = yaml.safe_load(file)
        if content is None:
            content = {}
        if not isinstance(content, dict) or not all(isinstance(block, dict) for block in content.values()):
            raise ValueError(f"{path}: expected a mapping of blocks (env ids and presets) to mappings of hyper-parameters")
        _PARSED[key] = content
    # A copy: callers merge into and pop from what they are given; an edited file has a new key and is read again.
    return copy.deepcopy(_PARSED[key])


def _env_block(content: dict[str, Any], env_id: str, where: str) -> tuple[str, dict[str, Any]] | None:
    """
    The block of ``content`` for ``env_id`` (or its base env), named for error messages after ``where`` it lies (a
    file, a file's preset block); ``None`` if it has none.
    """
    if env_id in content:
        return f"{where}: {env_id}", content[env_id]
    base = base_env_id(env_id)
    if base is not None and base in content:
        return f"{where}: {base} (base env of {env_id})", content[base]
    return None


def _preset_layers(content: dict[str, Any], preset: str, env_id: str, path: Path) -> list[tuple[str, Mapping[str, Any]]]:
    """
    The layers one file's preset block adds for ``env_id``: its own keys, then its sub-block for the env (or its base
    env), if any; none for ``paper`` (the env blocks are that preset) or a file without the preset.

    :raises ValueError: for a per-env sub-block that is not a mapping.
    """
    if preset == "paper" or preset not in content:
        return []
    block, where = content[preset], f"{path}: preset {preset}"
    sub_blocks = {name: value for name, value in block.items() if _ENV_ID.match(str(name))}
    for name, value in sub_blocks.items():
        if not isinstance(value, dict):
            raise ValueError(
                f"{where}: {name} must be a mapping of hyper-parameters (that env's values of the "
                f"preset), got {type(value).__name__}"
            )
    layers: list[tuple[str, Mapping[str, Any]]] = [
        (where, {key: value for key, value in block.items() if key not in sub_blocks})
    ]
    env_block = _env_block(sub_blocks, env_id, where)
    if env_block is not None:
        layers.append(env_block)
    return layers


def _check_keys(algo: str, block: Mapping[str, Any], source: str) -> None:
    allowed = ALLOWED_KEYS[algo]
    unknown = sorted(set(block) - allowed)
    if unknown:
        raise ValueError(
            f"Unknown hyper-parameter(s) {', '.join(map(repr, unknown))} for {algo} in {source}; "
            f"allowed keys: {', '.join(sorted(allowed))}"
        )


def _parse_node(node: ast.expr, text: str) -> Any:
    """The value of a whitelisted expression: literals, containers, ``dict(k=v, ...)`` and ``nn.<activation>``."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        operand = _parse_node(node.operand, text)
        if isinstance(operand, int | float) and not isinstance(operand, bool):
            return -operand if isinstance(node.op, ast.USub) else operand
    elif isinstance(node, ast.List):
        return [_parse_node(element, text) for element in node.elts]
    elif isinstance(node, ast.Tuple):
        return tuple(_parse_node(element, text) for element in node.elts)
    elif isinstance(node, ast.Dict):
        if all(key is not None for key in node.keys):
            return {_parse_node(key, text): _parse_node(value, text) for key, value in zip(node.keys, node.values)}  # type: ignore[arg-type]
    elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        if all(keyword.arg is not None for keyword in node.keywords):
            return {keyword.arg: _parse_node(keyword.value, text) for keyword in node.keywords}
    elif isinstance(node, ast.Attribute):
        dotted = ast.unparse(node)
        for prefix in ("nn.", "th.nn.", "torch.nn."):
            name = dotted.removeprefix(prefix)
            if dotted.startswith(prefix) and name in ACTIVATION_FUNCTIONS:
                return ACTIVATION_FUNCTIONS[name]
    raise ValueError(
        f"Unsupported expression {ast.unparse(node)!r} in {text!r}: only literals, dict(...) and "
        f"nn.<activation> ({', '.join(ACTIVATION_FUNCTIONS)}) are allowed"
    )


def parse_kwargs(value: str | Mapping[str, Any] | None, key: str = "kwargs") -> dict[str, Any]:
    """
    Parse an rl-zoo kwargs string such as ``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"`` without ``eval``.

    :param value: the string (or an already parsed mapping, returned as a dict; ``None`` gives ``{}``).
    :param key: the hyper-parameter's name, for error messages.
    :return: the keyword arguments.
    :raises ValueError: for anything but literals, ``dict(...)``, ``{...}`` and whitelisted activations, or when the
        result is not a dict with string keys.
    """
    if value is None:
        return {}
    if isinstance(value, Mapping):
        return dict(value)
    if not isinstance(value, str):
        raise ValueError(f"{key} must be a dict or a string like 'dict(a=1)', got {type(value).__name__}")
    try:
        tree = ast.parse(value.strip(), mode="eval")
    except SyntaxError as error:
        raise ValueError(f"{key}: cannot parse {value!r}: {error.msg}") from None
    parsed = _parse_node(tree.body, value)
    if not isinstance(parsed, dict) or not all(isinstance(name, str) for name in parsed):
        raise ValueError(f"{key} must describe a dict with string keys, got {value!r}")
    return parsed


def load_hyperparams(
    algo: str,
    env_id: str,
    preset: str = "paper",
    conf_file: str | os.PathLike | None = None,
    overrides: Mapping[str, Any] | None = None,
    parse: bool = True,
) -> dict[str, Any]:
    """
    The hyper-parameters of ``algo`` on ``env_id`` under ``preset``.

    :param algo: a key of :data:`ALLOWED_KEYS` (``"hip3"``, ``"mbpo"``, ...): reads ``<algo>.yml`` of
        :func:`default_hyperparams_dir`.
    :param env_id: a gymnasium id with a block in the file; a novel-task id falls back on its base env's block.
    :param preset: ``"paper"`` (Table 6), ``"midi"``, ``"mini"`` or ``"smoke"``.
    :param conf_file: a YAML file of the same layout whose values override the shipped ones.
    :param overrides: last-word values (e.g. from the command line), checked like the files' keys.
    :param parse: turn string values of :data:`KWARGS_KEYS` into dicts (:func:`parse_kwargs`). With ``False`` they stay
        strings, for rl-zoo, which evaluates them itself; they are still parsed once, so an unsafe string never
        reaches it.
    :return: a new dict; ``n_timesteps`` as an int.
    :raises ValueError: for an unknown algo, preset, env id (naming the env blocks there are) or key (naming the
        allowed ones), or a kwargs string that is not a plain dict.
    """
    if algo not in ALLOWED_KEYS:
        raise ValueError(f"Unknown algo {algo!r}: expected one of {', '.join(ALLOWED_KEYS)}")
    if preset not in PRESETS:
        raise ValueError(f"Unknown preset {preset!r}: expected one of {', '.join(PRESETS)}")
    paths = [default_hyperparams_dir() / f"{algo}.yml"]
    if conf_file is not None:
        paths.append(Path(conf_file))

    layers: list[tuple[str, Mapping[str, Any]]] = []
    known_envs: set[str] = set()
    env_found = False
    for path in paths:
        content = _read_yaml(path)
        known_envs.update(name for name in content if name not in PRESETS)
        env_block = _env_block(content, env_id, str(path))
        if env_block is not None:
            layers.append(env_block)
            env_found = True
        layers.extend(_preset_layers(content, preset, env_id, path))
    if not env_found:
        raise ValueError(
            f"No {algo} hyper-parameters for env {env_id!r} in {', '.join(map(str, paths))}; "
            f"known env ids: {', '.join(sorted(known_envs))}"
        )
    if overrides:
        layers.append(("overrides", overrides))

    hyperparams: dict[str, Any] = {}
    for source, block in layers:
        _check_keys(algo, block, source)
        hyperparams.update(block)
    for key in KWARGS_KEYS:
        if key in hyperparams:
            parsed = parse_kwargs(hyperparams[key], key)
            if parse:
                hyperparams[key] = parsed
    if "n_timesteps" in hyperparams:
        hyperparams["n_timesteps"] = int(hyperparams["n_timesteps"])
    return hyperparams
