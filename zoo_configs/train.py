"""
rl-zoo3's ``train.py`` with this package's algorithms and hyper-parameter files.

    python zoo_configs/train.py --algo sac --env HopperNovel-v4 -n 200
    python zoo_configs/train.py --algo mosaic --env sb3_hip3/ModelEnv-v0 --preset smoke \\
        --env-kwargs ensemble_path:"'ensemble.pt'" dataset_path:"'hopper-random.npz'"

Every rl-zoo3 option works as in ``python -m rl_zoo3.train``. What this wrapper adds, the way rl-zoo3's docs show for
external algorithms (entries in ``rl_zoo3.ALGOS``, the hyper-parameters passed with ``-conf``):

- ``mosaic`` is registered as an rl-zoo3 algorithm (``sb3_hip3.MOSAIC``); importing ``sb3_hip3`` registers the
  novel-task envs and ``sb3_hip3/ModelEnv-v0``, the learned model as a gymnasium env.
- For ``sac`` and ``mosaic`` the hyper-parameters come from this repository's ``hyperparams/<algo>.yml``, resolved by
  :func:`sb3_hip3.hyperparameters.load_hyperparams` for ``--env`` and ``--preset`` (``paper``, ``mini`` or
  ``smoke``; default ``paper``). ``-conf FILE`` is an override file of the same layout and ``-params key:value``
  overrides single keys; both are checked against the algorithm's keys. The resolved block is handed to rl-zoo3 as
  its ``-conf`` file, and rl-zoo3 saves it as ``config.yml`` in the run folder.
- For ``mosaic``, the model-env keys become rl-zoo3's: ``rollout_batch_size`` is ``n_envs`` and ``rollout_length`` the
  model env's ``horizon``; ``ensemble_kwargs`` (how the ensemble was fitted) is dropped. ``--env-kwargs`` are merged
  into the file's ``env_kwargs`` key by key, and the merged kwargs also build the evaluation env.

Any other ``--algo`` goes to rl-zoo3 unchanged, with rl-zoo3's own hyper-parameters.
"""

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

import rl_zoo3
import rl_zoo3.train
import yaml
from rl_zoo3.utils import StoreDict

import sb3_hip3
from sb3_hip3.dynamics.model_gym_env import MODEL_ENV_ID
from sb3_hip3.hyperparameters import PRESETS, load_hyperparams

#: Algorithms whose hyper-parameters this wrapper reads from ``hyperparams/``.
OUR_HYPERPARAMS = ("sac", "mosaic")


def register_algorithms() -> None:
    """Make ``--algo mosaic`` known to rl-zoo3 (its train, enjoy and exp-manager code all read this one dict)."""
    rl_zoo3.ALGOS["mosaic"] = sb3_hip3.MOSAIC


def zoo_hyperparams(algo: str, env_id: str, hyperparams: dict[str, Any], env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """
    One resolved block of ours as rl-zoo3 takes it.

    :param algo: ``"sac"`` or ``"mosaic"``.
    :param env_id: the env the block is for.
    :param hyperparams: ``load_hyperparams(..., parse=False)``: kwargs strings are left for rl-zoo3 to evaluate.
    :param env_kwargs: ``--env-kwargs`` of the command line, merged over the block's ``env_kwargs``.
    :return: a new dict of rl-zoo3 keys and constructor arguments.
    """
    block = dict(hyperparams)
    merged_env_kwargs = {**block.pop("env_kwargs", {}), **env_kwargs}
    if algo == "mosaic":
        block.pop("ensemble_kwargs", None)
        rollout_length = block.pop("rollout_length", None)
        if "rollout_batch_size" in block:
            block["n_envs"] = block.pop("rollout_batch_size")
        if env_id == MODEL_ENV_ID and rollout_length is not None:
            merged_env_kwargs.setdefault("horizon", rollout_length)
    if merged_env_kwargs:
        block["env_kwargs"] = merged_env_kwargs
    return _plain(block)


def _plain(value: Any) -> Any:
    """Tuples (e.g. from ``-params``) as lists, the form ``yaml.safe_dump`` writes and rl-zoo3's ``safe_load`` reads."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    return value


def _parser() -> argparse.ArgumentParser:
    # Only the options this wrapper reads; everything else is left in the command line for rl-zoo3.
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--preset", default="paper", choices=PRESETS, help="preset of hyperparams/<algo>.yml")
    parser.add_argument("-conf", "--conf-file", default=None)
    parser.add_argument("-params", "--hyperparams", nargs="+", action=StoreDict, default={})
    parser.add_argument("--env-kwargs", nargs="+", action=StoreDict, default={})
    return parser


def main(argv: list[str] | None = None) -> None:
    """
    Run rl-zoo3's training with our algorithms and hyper-parameters.

    :param argv: command-line arguments (default: ``sys.argv[1:]``).
    """
    register_algorithms()
    args, zoo_args = _parser().parse_known_args(sys.argv[1:] if argv is None else argv)
    if args.algo not in OUR_HYPERPARAMS:
        sys.argv = [sys.argv[0], *(sys.argv[1:] if argv is None else argv)]
        rl_zoo3.train.train()
        return

    hyperparams = load_hyperparams(
        args.algo, args.env, preset=args.preset, conf_file=args.conf_file, overrides=args.hyperparams, parse=False
    )
    block = zoo_hyperparams(args.algo, args.env, hyperparams, args.env_kwargs)
    with tempfile.TemporaryDirectory(prefix="sb3_hip3-zoo-") as folder:
        conf_file = Path(folder) / f"{args.algo}.yml"
        conf_file.write_text(yaml.safe_dump({args.env: block}, sort_keys=True))
        zoo_argv = [*zoo_args, "--algo", args.algo, "--env", args.env, "-conf", str(conf_file)]
        if "env_kwargs" in block:
            # rl-zoo3 builds its evaluation env from command-line env kwargs only, never from the file's.
            zoo_argv += ["--env-kwargs", *(f"{key}:{value!r}" for key, value in block["env_kwargs"].items())]
        sys.argv = [sys.argv[0], *zoo_argv]
        rl_zoo3.train.train()


if __name__ == "__main__":
    main()
