"""``shera-dask run``: the main job (also what ``shera-dask`` with no arguments does)."""

from __future__ import annotations

import argparse
import json

from ..config import DEFAULT_OUT, load_config
from ..errors import ConfigError
from ..replacement import replacement_path
from ..store import is_store, store_attrs
from ..workflow import TooManyGalaxies, run
from . import add_command


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = add_command(
        subparsers, "run",
        "Reconvolve every galaxy of a catalogue for every shear x rotation, add noise, measure all images and "
        "write them to a Zarr store that xarray.open_zarr opens. Without a configuration file: the bundled real "
        "COSMOS sample for a deep ground-based survey (Kolmogorov 0.7\" seeing, 0.2\" pixels), 14 shears x 2 "
        "rotations x (noiseless + 1 noisy), on a local cluster of 2 workers.",
    )
    parser.add_argument("config", nargs="?", default=None, metavar="CONFIG.yaml",
                        help="run configuration (see workflows/); default: the built-in deep-survey run")
    parser.add_argument("--out", default=None, metavar="STORE.zarr",
                        help=f"output Zarr store (default: the configuration's out, or {DEFAULT_OUT})")
    parser.add_argument("--workers", type=int, default=None, metavar="N", help="local worker processes")
    parser.add_argument("--batch-size", type=int, default=None, metavar="K", help="galaxies per task and chunk")
    parser.add_argument("--seed", type=int, default=None, metavar="S", help="run seed of the noise")
    parser.add_argument("--galaxies", type=int, default=None, metavar="N", help="only the first N galaxies")
    parser.add_argument("--paired-noise", action="store_true", default=None,
                        help="the same noise field for every shear set of a (galaxy, rotation, realisation): "
                             "noise bias measured precisely from few galaxies (noise: {paired: true})")
    parser.add_argument("--cluster", default=None, metavar="local|ADDRESS|slurm|...",
                        help="where to run: a local cluster, a scheduler address (tcp://HOST:PORT) "
                             "or a batch system (dask-jobqueue)")
    jobs = parser.add_mutually_exclusive_group()
    jobs.add_argument("--jobs", type=int, default=None, metavar="N",
                      help="batch jobs to submit (with --cluster slurm|pbs|...)")
    jobs.add_argument("--min-jobs", type=int, default=None, metavar="N",
                      help="adaptive scaling: at least N batch jobs (with --max-jobs)")
    parser.add_argument("--max-jobs", type=int, default=None, metavar="N",
                        help="adaptive scaling: at most N batch jobs (with --min-jobs)")
    parser.add_argument("--resume", action="store_true",
                        help="complete an interrupted run's store, recomputing damaged batches too (without "
                             "CONFIG.yaml: the configuration recorded in the store)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing store: the new one is built beside it (.STORE.new) and swapped "
                             "in when complete, the old one untouched until then; with --resume: complete such "
                             "an interrupted replacement")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=main)
    return parser


def main(args: argparse.Namespace) -> int:
    try:
        summary = run(config_from_args(args), resume=args.resume, overwrite=args.overwrite, progress=not args.quiet)
    except TooManyGalaxies as exc:
        if args.galaxies is None:
            raise
        raise ConfigError(exc.line("--galaxies")) from None
    print(summary)
    return 1 if summary.failed_estimators else 0  # an estimator that failed on every image: written, not fine


def config_from_args(args: argparse.Namespace):
    """The run's :class:`~shera_dask.config.RunConfig`: the YAML file (or the store's record, or the
    defaults) with the command-line flags on top."""
    base = None
    if args.resume and args.config is None:
        # `run --out STORE --resume` alone: finish the run recorded in the store
        out = args.out or DEFAULT_OUT
        # --overwrite --resume completes the replacement: the configuration is the one it was started with
        recorded = replacement_path(out) if args.overwrite else out
        if is_store(recorded):
            base = json.loads(store_attrs(recorded)["config"])
    return load_config(
        args.config,
        base=base,
        out=args.out if base is None else out,
        seed=args.seed,
        batch_size=args.batch_size,
        galaxies=args.galaxies,
        **{"noise.paired": getattr(args, "paired_noise", None),
           "cluster.kind": args.cluster, "cluster.workers": args.workers, "cluster.jobs": args.jobs,
           "cluster.min_jobs": args.min_jobs, "cluster.max_jobs": args.max_jobs},
    )
