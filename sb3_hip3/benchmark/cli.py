"""
``python -m sb3_hip3.benchmark``: the command line of :func:`~sb3_hip3.benchmark.run_benchmark`.
"""

import argparse
import os
import sys

from sb3_hip3.benchmark.protocol import ABLATIONS, DEFAULT_METHODS, FAMILY_ENV_IDS, METHODS, TASKS, TRACKED_CELLS
from sb3_hip3.benchmark.report import rewrite_report, summary_table
from sb3_hip3.benchmark.schedule import run_benchmark
from sb3_hip3.benchmark.store import Layout, results_folder
from sb3_hip3.data import DATASET_KINDS
from sb3_hip3.hyperparameters import PRESETS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_hip3.benchmark", description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=PRESETS, default="mini")
    parser.add_argument("--data-dir", default=None, help="folder of ready <family>-<kind>.npz datasets")
    parser.add_argument("--out", default="benchmarks/results", help="results root (default: %(default)s)")
    parser.add_argument("--only", nargs="+", default=None, help="cells as <family>-<kind>, e.g. hopper-random walker2d-medium")
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(DEFAULT_METHODS))
    parser.add_argument("--ablation", choices=sorted(ABLATIONS), default=None)
    parser.add_argument("--variants", nargs="+", default=None, help="with --ablation: its variants to run, e.g. K=1 K=3")
    parser.add_argument("--jobs", type=int, default=2, help="parallel processes (one torch thread each)")
    parser.add_argument(
        "--pool-jobs", type=int, default=1, help="processes per HiP3 / LS-pool offline job, one per reference vector at most"
    )
    parser.add_argument("--device", default="cpu", help="PyTorch device of every job (default: %(default)s)")
    parser.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run the jobs as Ray tasks: 'local' starts Ray here with --jobs CPUs, an address (or 'auto') joins a cluster",
    )
    parser.add_argument("--gpus-per-job", type=float, default=0.25, help="with --ray and a CUDA --device: GPU share per job")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="run no job: write the results folder's REPORT.md and tables again from its finished jobs",
    )
    args = parser.parse_args(argv)
    if args.report_only:
        root = results_folder(args.out, args.preset, args.ablation)
        if not os.path.isdir(os.path.join(root, "jobs")):
            parser.error(f"--report-only: {root} holds no jobs")
        layout = Layout(root, args.data_dir, args.preset, results_root=args.out)
        runs = rewrite_report(layout, args.preset, args.ablation)
        print(summary_table(runs).to_string(index=False) if not runs.empty else "No finished online job.")
        return 0
    cells = list(TRACKED_CELLS)
    if args.only:
        cells = []
        for name in args.only:
            family, _, kind = name.partition("-")
            if family not in FAMILY_ENV_IDS or kind not in DATASET_KINDS:
                parser.error(f"unknown cell {name!r}: expected <{'|'.join(FAMILY_ENV_IDS)}>-<{'|'.join(DATASET_KINDS)}>")
            cells.append((FAMILY_ENV_IDS[family], kind))
    command = "python -m sb3_hip3.benchmark " + " ".join(sys.argv[1:] if argv is None else argv)
    runs = run_benchmark(
        args.preset,
        args.out,
        args.data_dir,
        cells,
        args.tasks,
        args.seeds,
        args.methods,
        args.ablation,
        args.jobs,
        command=command,
        variants=args.variants,
        device=args.device,
        ray_address=args.ray,
        gpus_per_job=args.gpus_per_job,
        pool_jobs=args.pool_jobs,
    )
    print(summary_table(runs).to_string(index=False) if not runs.empty else "No finished online job.")
    return 0
