"""
Command line: generate a dataset with D4RL's recipe and write it as ``.npz``.

``python -m sb3_hip3.data --env Hopper-v4 --kind medium-replay --size 200000 --out hopper-medium-replay.npz``
"""

import argparse
import sys

from sb3_hip3.data.generate import DATASET_KINDS, make_dataset


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_hip3.data",
        description="Generate an offline dataset with D4RL's recipe (SB3 SAC behaviour policies) and write it as .npz.",
        epilog="Negative returns need the '=' form: --target-return=-1e3.",
    )
    parser.add_argument("--env", required=True, help="gymnasium env id with Box spaces, e.g. Hopper-v4")
    parser.add_argument("--kind", required=True, choices=DATASET_KINDS, help="dataset kind")
    parser.add_argument(
        "--size",
        type=int,
        default=None,
        help="transitions (per part for medium-expert); required except for medium-replay, whose whole replay buffer "
        "is kept without it",
    )
    parser.add_argument("--out", required=True, help="the .npz file to write (atomically)")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the behaviour policy, its training and the collection (default: 0)"
    )
    parser.add_argument(
        "--cache-dir", default=None, help="cache of datasets and resumable training checkpoints (none: nothing is kept)"
    )
    parser.add_argument(
        "--target-return", type=float, default=None, help="raw return of the medium stop (default: the family's)"
    )
    parser.add_argument(
        "--expert-target-return",
        type=float,
        default=None,
        help="raw return of the expert stop (default: the family's, else none)",
    )
    parser.add_argument(
        "--expert-steps", type=int, default=1_000_000, help="SAC step budget of the training run (default: %(default)s)"
    )
    parser.add_argument("--eval-freq", type=int, default=10_000, help="SAC steps between evaluations (default: %(default)s)")
    parser.add_argument(
        "--n-eval-episodes", type=int, default=5, help="stochastic episodes per evaluation (default: %(default)s)"
    )
    parser.add_argument("--learning-starts", type=int, default=10_000, help="SAC's learning_starts (default: %(default)s)")
    parser.add_argument(
        "--checkpoint-freq", type=int, default=50_000, help="SAC steps between checkpoints (default: %(default)s)"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    parser.add_argument(
        "-v", "--verbose", type=int, default=1, help="0: quiet, 1: evaluations, stops and cache hits (default: 1)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status: 2 for bad arguments (such as an unknown env id), 1 if SAC fell short."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.size is None and args.kind != "medium-replay":
        parser.error(f"--size is required for --kind {args.kind}")
    try:
        dataset = make_dataset(
            args.env,
            args.kind,
            args.size,
            seed=args.seed,
            cache_dir=args.cache_dir,
            target_return=args.target_return,
            expert_target_return=args.expert_target_return,
            expert_steps=args.expert_steps,
            eval_freq=args.eval_freq,
            n_eval_episodes=args.n_eval_episodes,
            learning_starts=args.learning_starts,
            checkpoint_freq=args.checkpoint_freq,
            progress_bar=not args.no_progress,
            verbose=args.verbose,
        )
    except ValueError as error:
        parser.error(str(error))
    except RuntimeError as error:
        # The medium target was not reached within the budget; the checkpoint lets a rerun with more steps go on.
        print(f"{parser.prog}: {error}", file=sys.stderr)
        return 1
    dataset.save(args.out)
    stats = dataset.metadata
    if stats["behaviour_score"] is not None:
        behaviour = f"behaviour score {stats['behaviour_score']:.1f} (D4RL normalized)"
    elif stats["behaviour_return"] is not None:
        behaviour = f"behaviour return {stats['behaviour_return']:.1f} (no D4RL reference returns for this env)"
    else:
        behaviour = "no complete episode to score"
    if stats["behaviour_episodes"]:
        behaviour += f", mean over {stats['behaviour_episodes']} complete episodes"
    print(f"{args.out}: {len(dataset)} transitions, {dataset.n_episodes} episodes, {behaviour}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
