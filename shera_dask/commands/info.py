"""``shera-dask info [SOURCE]``: summarise a galaxy catalogue without reading its pixels.

SOURCE is a bundled sample name (default ``bundled``), a RealGalaxyCatalog FITS file or a
SHERA per-galaxy folder; stamp sizes come from the FITS headers.
"""

from __future__ import annotations

import argparse

import numpy as np

from ..catalog import open_catalog
from ..errors import DataError
from . import add_command, plain


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = add_command(subparsers, "info", plain(__doc__))
    p.add_argument("source", nargs="?", default="bundled",
                   help="bundled sample name (bundled, cosmos26, aegis, ...: an unknown name lists them all; "
                        "cosmos23.5: metadata only, no images) or catalogue path (default: bundled)")
    p.set_defaults(func=run)
    return p


def _range(values, fmt: str = ".2f") -> str:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return "unknown"
    text = f"{finite.min():{fmt}} .. {finite.max():{fmt}}"
    if finite.size < values.size:
        text += f" ({values.size - finite.size} unknown)"
    return text


def summary_lines(source: str = "bundled") -> list[str]:
    """The lines ``shera-dask info`` prints for ``source``."""
    cat = open_catalog(source)
    t = cat.table
    names, counts = np.unique(t["source"], return_counts=True)
    lines = [f"catalogue: {source}", f"{len(cat)} galaxies"
             + (f" ({', '.join(f'{n} {s}' for s, n in zip(names, counts))})" if len(names) > 1 else "")]
    if len(cat) == 0:
        return lines
    try:
        sides = cat.stamp_shapes().max(axis=1)
        sizes = f"{sides.min()} / {np.median(sides):g} / {sides.max()}"
    except DataError as exc:  # e.g. the bright 23.5 sample, whose images are not bundled
        sizes = f"unknown ({exc})"
    lines += [
        f"stamp size (pixels, longest side) min / median / max: {sizes}",
        f"magnitude range: {_range(t['mag'])}",
        f"pixel scale (arcsec): {', '.join(f'{s:g}' for s in np.unique(t['pixel_scale']))}",
        f"weight range: {_range(t['weight'], '.3g')}",
        f"half-light radius r_half (pixels): {_range(t['r_half'], '.1f')}",
    ]
    if "sersic_n" in t:  # parametric fits: the store's sersic_n, the bias trend in Sersic n
        lines.append(f"Sersic index n (single-Sersic fits): {_range(t['sersic_n'], '.2f')}")
    return lines


def run(args) -> int:
    print("\n".join(summary_lines(args.source)))
    return 0
