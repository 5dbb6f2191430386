"""``shera-dask validate [--out DIR]``: the paper's section 8 tests on the bundled sample.

Runs the Fourier-space shear accuracy test, the random-rotation test, original vs
rotated shapes, the comparison with and without pseudo-deconvolution and the
sheared COSMOS noise test; prints each number next to the paper's and writes
``report.md``, ``results.json`` and PNG figures into DIR.  Exit status 1 when a
threshold is missed.
"""

from __future__ import annotations

import sys

from ..validation import VALIDATION_TESTS, format_number, run_validation
from . import add_command, plain

#: the --tests names
TESTS = VALIDATION_TESTS


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "validate", plain(__doc__, 2))
    p.add_argument("--out", default="shera-validation", metavar="DIR", help="report folder (shera-validation)")
    p.add_argument("--catalog", default="bundled", help="catalogue (bundled sample name or FITS path)")
    p.add_argument("--galaxies", type=int, default=None, metavar="N", help="only the first N galaxies")
    p.add_argument("--tests", default=None,
                   help=f"comma-separated subset of {','.join(TESTS)} (default: all)")
    p.add_argument("--noise-realizations", type=int, default=2, metavar="K",
                   help="noise fields per galaxy in the COSMOS-noise test (2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random rotations and noise fields (0)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=run)


def _stage(message: str) -> None:
    print(f"shera-dask validate: {message}", file=sys.stderr, flush=True)


def run(args) -> int:
    tests = [t.strip() for t in args.tests.split(",")] if args.tests else None
    res = run_validation(args.out, catalog=args.catalog, max_galaxies=args.galaxies, tests=tests,
                         figures=not args.no_figures, noise_realizations=args.noise_realizations,
                         seed=args.seed, stage=_stage)
    width = max((len(r["test"]) + len(r["quantity"]) for r in res["checks"]), default=0) + 3
    for r in res["checks"]:
        ok = r.get("not_run") or {True: "ok", False: "FAIL", None: ""}[r["passed"]]
        paper = "-" if r["paper"] is None else format_number(r["paper"])
        print(f"{r['test'] + ': ' + r['quantity']:<{width}} {format_number(r['value']):>26}   paper {paper:<22} {ok}")
    for name, msg in res["errors"].items():
        print(f"{name}: error: {msg}")
    print(f"report: {args.out}/report.md ({res['elapsed_s']:.0f} s)")
    return 0 if res["passed"] else 1
