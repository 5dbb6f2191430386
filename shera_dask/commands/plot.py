"""``shera-dask plot STORE [--out DIR]``: the run's figures as PNG files.

Draws the shear-fit figure (paper Fig. 7, noiseless and noisy), the bias
trends in R2, |e| and Sersic n (Fig. 6), e_rms against magnitude (Fig. 8) and
the stamp triptych of one galaxy (Fig. 4).
"""

from __future__ import annotations

import pathlib
import sys

from ..integrity import require_intact
from ..plots import plot_run
from ..results import open_measurements
from . import add_command, plain


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "plot", plain(__doc__, 2))
    p.add_argument("store", help="Zarr store written by `shera-dask run`")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="folder for the PNG files (default: STORE's folder / <store name>_plots)")
    p.add_argument("--galaxy", type=int, default=None, help="IDENT of the galaxy of the stamp figure")
    p.add_argument("--bootstrap", type=int, default=200, metavar="N", help="bootstrap resamplings (200)")
    p.add_argument("--partial", action="store_true",
                   help="plot an unfinished run's completed galaxies (otherwise refused)")
    p.add_argument("--estimator", default=None, metavar="NAME",
                   help="the fits of the estimator of group measurements/NAME (default: the run's first)")
    p.set_defaults(func=run)


def run(args) -> int:
    ds = open_measurements(args.store, partial=args.partial, estimator=args.estimator)
    if "partial" in ds.attrs:
        print(f"PARTIAL: an unfinished run, plotted from the {ds.attrs['partial']} completed so far")
    store = pathlib.Path(args.store)
    out = pathlib.Path(args.out) if args.out else store.parent / f"{store.name.split('.')[0]}_plots"
    skipped = []
    try:
        paths = plot_run(ds, out, n_bootstrap=args.bootstrap, galaxy=args.galaxy, skipped=skipped)
    except ValueError as exc:  # a stamp whose chunk does not match its checksum (zarr checks on reading)
        if "checksum" not in str(exc):
            raise

        require_intact(args.store, deep=True, shown=args.store)  # names it
        raise
    for p in paths:
        print(p)
    for name, why in skipped:  # one line each, beside the notes: standard output lists the files only
        print(f"shera-dask plot: note: {name} not drawn: {why}", file=sys.stderr)
    return 0
