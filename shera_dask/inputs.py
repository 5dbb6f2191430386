"""Content digests of a run's input files: recorded in its store, compared when it is resumed.

A resumed run must compute its remaining batches from the very inputs the finished
ones came from, or the store mixes two runs.  The configuration record catches a
changed setting but not a file changed at the same path, so :func:`input_digests`
hashes (SHA-256) the content of every input file of a run on the client, once per
run, and the store keeps the result in its root attribute ``input_digests`` (a JSON
string: ``{file: {"kind": KIND, "bytes": N, "sha256": HEX}}``, files of the package's
own data named ``bundled:<path>`` so that another installation of the same version
matches).  A resume recomputes them and :func:`changed_input` names the first file
that differs, is missing, or is new.

Which files a run reads is asked of every registered *input kind*, in registration
order (a file listed by two kinds counts once, under the first):

``catalogue``
    the catalogue FITS table(s), their parametric-fits companions (``*_fits.fits``)
    and the galaxy image and PSF files of the run's galaxies (GalSim's multi-file
    layout, SHERA's per-galaxy files);
``target PSF``
    a target PSF stamp (``target.psf: {kind: stamp, path: ...}``) or per-galaxy PSF
    file (``{kind: per_galaxy, path: ...}``);
``noise correlation``
    the COSMOS noise correlation function, where the noise model uses it;
``plugin``
    the source file of each plugin estimator's module (``package.module:function``).

A new kind of input registers with :func:`register_input_kind`::

    from shera_dask.inputs import register_input_kind

    def psfex_files(config, catalog, rows):
        spec = config.target.psf
        return [spec["path"]] if spec.get("kind") == "psfex" else []

    register_input_kind("PSFEx model", psfex_files)
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Iterable

from .catalog import bundled_path, parse_path_hdu
from .config import BUNDLED_PREFIX
from .errors import ConfigError
from .noise import COSMOS_CF_PATH

#: root attribute of a store holding its inputs' digests
ATTRIBUTE = "input_digests"
#: kind name -> function (config, catalog, rows) -> iterable of file paths
_KINDS: dict[str, Callable] = {}


def register_input_kind(kind: str, files: Callable[..., Iterable[str | os.PathLike]]) -> None:
    """Make the files of a kind of input part of every run's digests.

    Parameters
    ----------
    kind : str
        A short name for messages (``"PSFEx model"``); registering a name again replaces it.
    files : callable
        ``files(config, catalog, rows) -> iterable of paths``: the files of this kind
        that a run of ``config`` (:class:`~shera_dask.config.RunConfig`) reads for the
        catalogue rows ``rows`` (int array) of ``catalog``
        (:class:`~shera_dask.catalog.Catalog`); empty when the run has none.  It runs
        on the client, once per run, and must not read the files (they are hashed
        afterwards, concurrently).
    """
    if not isinstance(kind, str) or not kind:
        raise TypeError("an input kind needs a name")
    if not callable(files):
        raise TypeError(f"input kind {kind!r}: files must be a function (config, catalog, rows) -> paths")
    _KINDS[kind] = files


def input_kinds() -> list[str]:
    """The registered input kinds, in order."""
    return list(_KINDS)


def _catalogue_files(config, catalog, rows):
    return catalog.input_files(rows)


def _target_psf_files(config, catalog, rows):
    spec = config.target.psf
    path = spec.get("path")
    kind = str(spec.get("kind", "")).lower()
    if kind not in ("stamp", "per_galaxy", "psfex", "piff") or not isinstance(path, str):
        return []
    if kind in ("psfex", "piff"):
        return [Path(path)]
    if path.startswith(BUNDLED_PREFIX):
        path = str(bundled_path(path[len(BUNDLED_PREFIX):].split(":")[0]))
    return [parse_path_hdu(path)[0] if str(spec.get("kind")).lower() == "stamp" else Path(path)]


def _noise_correlation_files(config, catalog, rows):
    noise = config.noise_config()
    uses = noise.padding == "noise" or noise.whiten or bool(noise.symmetrize) or noise.propagate
    return [COSMOS_CF_PATH] if uses and noise.correlation == "cosmos" else []


def _plugin_files(config, catalog, rows):
    out = []
    for est in config.estimators():
        if est.function:
            module = est.function.split(":", 1)[0]
            try:
                spec = importlib.util.find_spec(module)
            except (ImportError, ValueError):
                spec = None
            if spec is not None and spec.origin and Path(spec.origin).is_file():
                out.append(Path(spec.origin))
    return out


register_input_kind("catalogue", _catalogue_files)
register_input_kind("target PSF", _target_psf_files)
register_input_kind("noise correlation", _noise_correlation_files)
register_input_kind("plugin", _plugin_files)


def _name(path: Path) -> str:
    """How a file is named in the record: ``bundled:<path>`` inside the package data, else absolute."""
    path = Path(path).expanduser().resolve()
    data = bundled_path().resolve()
    try:
        return f"bundled:{path.relative_to(data).as_posix()}"
    except ValueError:
        return str(path)


def input_files(config, catalog, rows) -> list[tuple[str, Path]]:
    """``(kind, path)`` of every input file of a run, each file once (see the module docstring)."""
    seen: dict[Path, str] = {}
    for kind, files in _KINDS.items():
        for f in files(config, catalog, rows):
            path = Path(f).expanduser().resolve()
            seen.setdefault(path, kind)
    return [(kind, path) for path, kind in seen.items()]


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 of a file's content (hex)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def input_digests(config, catalog, rows, *, threads: int = 4, announce=None) -> dict:
    """``{file: {"kind", "bytes", "sha256"}}`` of every input file of a run (files hashed concurrently).

    ``announce(n_files, n_bytes)``, if given, is called before the hashing starts.

    Raises
    ------
    ConfigError
        An input file cannot be read.
    """
    listed = input_files(config, catalog, rows)
    sizes = {}
    for kind, path in listed:
        try:
            sizes[path] = path.stat().st_size
        except OSError as exc:
            raise ConfigError(f"input file {str(path)!r} ({kind}) cannot be read: {exc.strerror or exc}") from None
    if announce is not None:
        announce(len(listed), sum(sizes.values()))

    def one(item):
        kind, path = item
        try:
            return _name(path), {"kind": kind, "bytes": sizes[path], "sha256": file_digest(path)}
        except OSError as exc:
            raise ConfigError(f"input file {str(path)!r} ({kind}) cannot be read: {exc.strerror or exc}") from None

    with ThreadPoolExecutor(max(1, min(threads, len(listed)))) as pool:
        return dict(pool.map(one, listed))


def changed_input(recorded: dict, current: dict) -> str | None:
    """Why ``current`` digests differ from ``recorded`` ones, naming the first file; None if they agree."""
    for name, was in recorded.items():
        now = current.get(name)
        if now is None:
            return f"input file {name} ({was.get('kind', 'input')}) is no longer one of the run's inputs"
        if now.get("sha256") != was.get("sha256"):
            sizes = f"; {was.get('bytes')} bytes then, {now.get('bytes')} now" \
                if was.get("bytes") != now.get("bytes") else ""
            return (f"input file {name} ({was.get('kind', 'input')}) has changed since the store was written "
                    f"(its SHA-256 content digest differs{sizes})")
    for name, now in current.items():
        if name not in recorded:
            return f"input file {name} ({now.get('kind', 'input')}) was not one of the run's inputs"
    return None


def recorded_digests(attrs: dict) -> dict | None:
    """The digests recorded in a store's root attributes, or None for a store without them."""
    text = attrs.get(ATTRIBUTE)
    if text is None:
        return None
    try:
        value = json.loads(text) if isinstance(text, str) else dict(text)
    except (TypeError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def check_unchanged(shown: str, attrs: dict, current: dict) -> None:
    """Refuse to resume a store whose recorded input digests differ from ``current``.

    Raises
    ------
    ConfigError
        ``cannot resume STORE: input file F (kind) has changed ...``; also when the
        store records no digests (written before they were recorded).
    """
    recorded = recorded_digests(attrs)
    if recorded is None:
        raise ConfigError(f"cannot resume {shown!r}: it records no digests of its input files (written by an "
                          "older shera-dask), so changed inputs could not be told; rerun it with --overwrite")
    why = changed_input(recorded, current)
    if why:
        raise ConfigError(f"cannot resume {shown!r}: {why}; restore it, or rerun the store with --overwrite")
