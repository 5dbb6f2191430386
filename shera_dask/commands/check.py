"""``shera-dask check STORE``: verify a store against its checksums and chunk records (read-only).

Reads every chunk of the store and checks that each batch's chunks are there, of the
size the batch wrote, and match the CRC-32C checksum they end with and the one the
batch recorded; also the records themselves and the ``completed`` flags.  Prints one
line: the store is intact (exit 0; an unfinished run is said, not an error), or which
arrays and batches are damaged and the command that repairs them (exit 2):
``shera-dask run --out STORE --resume`` recomputes damaged batches, ``shera-dask
measure`` a group it wrote.  Never changes the store and never waits for a writer.
"""

from __future__ import annotations

from ..integrity import require_intact
from . import add_command, plain


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "check", plain(__doc__, 2))
    p.add_argument("store", help="Zarr store written by `shera-dask run`")
    p.set_defaults(func=run)


def run(args) -> int:
    print(require_intact(args.store, deep=True, shown=args.store).line())
    return 0
