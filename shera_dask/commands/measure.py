"""``shera-dask measure STORE --estimator NAME|MODULE:FUNCTION``: measure a finished run's images again.

Runs one estimator (a built-in ``regauss``, ``ksb``, ``bj``, ``linear``, or a
plugin ``package.module:function``, see docs/estimators.md) on the stored
noiseless and noisy images, on the cluster, chunk by chunk, and writes the
store group ``measurements/NAME``; ``shera-dask fit STORE --estimator NAME``
then calibrates it.  An interrupted measurement resumes when run again; an
existing complete group needs ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import sys

import yaml

from ..errors import command_line
from ..remeasure import measure_store
from ..store import store_attrs
from . import add_command, plain


def _option(text: str):
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError:
        parsed = value
    return key.strip(), parsed


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = add_command(subparsers, "measure", plain(__doc__))
    p.add_argument("store", help="Zarr store written by `shera-dask run`")
    p.add_argument("--estimator", required=True, metavar="NAME|MODULE:FUNCTION",
                   help="regauss, ksb, bj, linear, or a plugin package.module:function")
    p.add_argument("--name", default=None, help="store group measurements/NAME (default: the estimator's name)")
    p.add_argument("--kind", choices=("shear", "distortion"), default=None,
                   help="what a plugin's e1, e2 estimate (default distortion; built-ins know theirs)")
    p.add_argument("--option", action="append", type=_option, default=[], metavar="KEY=VALUE",
                   help="a plugin option (repeatable; VALUE read as YAML: 3.0, true, [1, 2], text)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="N", help="local worker processes")
    where.add_argument("--cluster", default=None, metavar="local|ADDRESS|slurm|...",
                       help="where to run (default: the run's recorded cluster section)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing group of that name")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    cluster = None
    if args.workers is not None or args.cluster is not None:
        recorded = {}
        try:
            recorded = json.loads(store_attrs(args.store)["config"]).get("cluster", {})
        except Exception:  # noqa: BLE001 - measure_store reports an unreadable store itself
            pass
        if args.workers is not None:
            cluster = {"kind": "local", "workers": args.workers, "dashboard": False}
        elif args.cluster == recorded.get("kind"):
            cluster = recorded
        else:
            cluster = {"kind": args.cluster}
    result = measure_store(args.store, args.estimator, name=args.name, kind=args.kind,
                           options=dict(args.option) or None, overwrite=args.overwrite, cluster=cluster,
                           progress=not args.quiet)
    est = result["estimator"]

    for line in result["problems"]:  # each once, whichever workers met it
        print(f"shera-dask measure: note: {line}", file=sys.stderr)
    if result["failed_everywhere"]:
        print(f"shera-dask measure: error: estimator {est['name']!r} failed on every image: wrote group "
              f"{result['group']!r} of {args.store} with all of them flagged ESTIMATOR_ERROR", file=sys.stderr)
        return 1
    print(f"shera-dask measure: wrote group {result['group']!r} of {args.store} ({est['kind']} estimator "
          f"{est.get('function', est['name'])}; {result['n_measured']} galaxies measured in "
          f"{result['computed']} batch(es), {result['seconds']:.1f} s)")
    print(f"  calibrate it: {command_line('shera-dask', 'fit', args.store, '--estimator', est['name'])}")
    return 0
