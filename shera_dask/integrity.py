"""Whether a store holds what its batches wrote: checksums, chunk records, and the one line naming damage.

Every chunk of a store (layout 2, :data:`shera_dask.store.LAYOUT_VERSION`) ends in the
CRC-32C of its encoded bytes (zarr's ``crc32c`` codec), and every group with batch
arrays (the root, ``measurements/<name>``) has ``chunk_records``: per batch, the size
and checksum of each chunk file the batch wrote (:func:`shera_dask.store_chunks.create_chunk_records`),
and the chunks written at creation (coordinates, catalogue columns).  A deleted
chunk would read as the fill value (NaN: a galaxy silently dropped by the cuts); here
it is *missing*.  :func:`verify_store` checks, for every batch whose ``completed``
flags are set,

* that its record and its ``completed`` chunk decode (their own checksums),
* that every chunk it recorded exists with the recorded size (``missing``,
  ``truncated``, ``wrong size``): a ``stat`` per chunk, and
* with ``deep`` checking, that each chunk's content matches the checksum it ends with
  and the one recorded (``checksum mismatch``): every byte is read.

``shera-dask check`` verifies everything (deep); ``fit`` and ``plot`` every chunk's
presence and size, and the content of all but the image arrays (the arrays they read);
``measure`` everything (it reads the images); ``run --resume`` everything, and
recomputes the damaged batches.  :func:`damage_line` is the one line they all print,
naming each damaged array and batch and the command that repairs it.

Layout-1 stores (no checksums, no records) are read as before; they can only be
checked for chunks that do not decode, and a missing chunk cannot be told from an
empty one.  The ``calibration/*`` fits carry checksums but no records (a fit is
recomputed by ``shera-dask fit`` in seconds).
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import google_crc32c
import numpy as np
import zarr

from .errors import DataError, command_line
from .store import (
    CALIBRATION_GROUP,
    MEASUREMENTS_GROUP,
    STORE_MARKER,
    is_store,
    measurement_group,
    measurement_groups,
    store_attrs,
)
from .store_chunks import CHUNK_RECORDS, chunk_key, raw_chunk_layout, record_names

#: arrays that only ``check``, ``measure`` and ``run --resume`` read through (the images)
IMAGE_ARRAYS = ("noiseless", "noisy")


class StoreDamaged(DataError):
    """A store's chunks are not what its batches wrote; ``report`` says which."""

    def __init__(self, message: str, report: "StoreReport"):
        super().__init__(message)
        self.report = report


@dataclass(frozen=True)
class Damage:
    """One damaged chunk (or record).

    Attributes
    ----------
    group : str
        ``""`` (the root), ``measurements/<name>`` or ``calibration/...``.
    array : str
        The array in the group; ``chunk_records`` or ``completed`` for the records themselves.
    batch : int or None
        The batch that wrote it (None: written when the group was created).
    galaxies : (int, int) or None
        The batch's galaxies ``start, stop``.
    problem : str
        ``missing``, ``truncated``, ``wrong size``, ``checksum mismatch``, ``not recorded``, ``unreadable``.
    detail : str
        Sizes or the error, for the report.
    """

    group: str
    array: str
    batch: int | None
    galaxies: tuple | None
    problem: str
    detail: str = ""

    @property
    def name(self) -> str:
        return f"{self.group}/{self.array}" if self.group else self.array


@dataclass
class StoreReport:
    """What :func:`verify_store` found.

    Attributes
    ----------
    shown : str
        The store as the user named it.
    layout : int
        Its layout version (1: no checksums or records).
    batches : int
        Batches of the run; ``completed``: those the root records as complete.
    groups : dict
        ``measurements/<name>`` -> (complete batches, batches).
    chunks, bytes : int
        Chunks verified, and bytes read and checksummed (0 without ``deep``).
    damage : list of Damage
    repairs : dict
        Group -> the command that repairs its damage.
    """

    shown: str
    layout: int
    batches: int = 0
    completed: int = 0
    groups: dict = field(default_factory=dict)
    chunks: int = 0
    bytes: int = 0
    damage: list = field(default_factory=list)
    repairs: dict = field(default_factory=dict)

    def damaged_batches(self, groups=None) -> set:
        """Batches with damage in ``groups`` (default: every group with batch arrays)."""
        return {d.batch for d in self.damage if d.batch is not None and (groups is None or d.group in groups)}

    def line(self) -> str:
        """One line: the store is intact (and how complete), or what is damaged and how to repair it."""
        return damage_line(self) if self.damage else intact_line(self)


def _galaxy_range(galaxies) -> str:
    start, stop = galaxies
    return f"galaxy {start}" if stop - start == 1 else f"galaxies {start}-{stop - 1}"


def _batches_text(batches: list) -> str:
    runs, first, last = [], None, None
    for b in sorted(batches):
        if first is None:
            first = last = b
        elif b == last + 1:
            last = b
        else:
            runs.append((first, last))
            first = last = b
    runs.append((first, last))
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def damage_line(report: StoreReport, limit: int = 8) -> str:
    """``STORE is damaged: ARRAY batch B (galaxies a-b): PROBLEM; ...; repair it with `COMMAND```."""
    grouped: dict = {}
    for d in report.damage:
        grouped.setdefault((d.name, d.problem), []).append(d)
    items = []
    for (name, problem), ds in grouped.items():
        batches = sorted({d.batch for d in ds if d.batch is not None})
        if not batches:
            items.append(f"{name} (written at creation): {problem}")
        elif len(batches) == 1:
            items.append(f"{name} batch {batches[0]} ({_galaxy_range(ds[0].galaxies)}): {problem}")
        else:
            items.append(f"{name} batches {_batches_text(batches)}: {problem}")
    more = f"; and {len(items) - limit} more" if len(items) > limit else ""
    commands = list(dict.fromkeys(report.repairs[d.group] for d in report.damage if d.group in report.repairs))
    repair = ""
    if commands:
        repair = f"; repair it with `{commands[0]}`" + "".join(f", then `{c}`" for c in commands[1:])
    return f"{report.shown} is damaged: {'; '.join(items[:limit])}{more}{repair}"


def intact_line(report: StoreReport) -> str:
    """The one line of ``check`` on an undamaged store."""
    if report.layout < 2:
        head = (f"{report.shown}: every chunk decodes (layout {report.layout}: written before checksums and chunk "
                "records, so a deleted chunk cannot be told from an empty one)")
    else:
        head = (f"{report.shown}: intact: {report.chunks} chunks in {report.batches} batch(es) match their "
                f"checksums and chunk records ({report.bytes / 1e6:.1f} MB read)")
    unfinished = []
    if report.completed < report.batches:
        unfinished.append(f"the run has {report.completed} of {report.batches} batches "
                          f"(finish it with `{command_line(['shera-dask', 'run', '--out', report.shown, '--resume'])}`)")
    for group, (done, total) in report.groups.items():
        if done < total:
            unfinished.append(f"{group} has {done} of {total} batches")
    return head + ("; unfinished: " + ", ".join(unfinished) if unfinished else "")


# ------------------------------------------------------------------ reading chunks

def _meta(path: Path) -> dict | None:
    try:
        return json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return None


def _crc(data: bytes) -> int:
    return int(google_crc32c.value(data))


def _check_file(file: Path, size: int, crc: int, deep: bool) -> tuple[str, str, int] | None:
    """``(problem, detail, bytes read)`` of one recorded chunk file, or None (and bytes read) if it is good."""
    try:
        actual = file.stat().st_size
    except FileNotFoundError:
        return "missing", "no chunk file", 0
    if actual != size:
        problem = "truncated" if actual < size else "wrong size"
        return problem, f"{actual} bytes, {size} written", 0
    if not deep:
        return None
    data = file.read_bytes()
    stored = int.from_bytes(data[-4:], "little")
    if _crc(data[:-4]) != stored:
        return "checksum mismatch", "content does not match its checksum", len(data)
    if stored != crc:
        return "checksum mismatch", "not the chunk its batch wrote (checksum differs from the record)", len(data)
    return None


def _raw_row(root: Path, name: str, index: int):
    """Chunk ``index`` of a raw (checksummed) array, decoded; raises ValueError('missing'|...) when it cannot be."""
    layout = raw_chunk_layout(root, name)
    if layout is None:
        raise ValueError("unreadable", "not a raw array")
    file = root / chunk_key(name, index, len(layout.shape))
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise ValueError("missing", "no chunk file") from None
    if len(data) != layout.chunk_bytes:
        raise ValueError("truncated" if len(data) < layout.chunk_bytes else "wrong size",
                         f"{len(data)} bytes, {layout.chunk_bytes} expected")
    if layout.checksum:
        if _crc(data[:-4]) != int.from_bytes(data[-4:], "little"):
            raise ValueError("checksum mismatch", "content does not match its checksum")
        data = data[:-4]
    return np.frombuffer(data, dtype=layout.dtype).reshape(layout.chunks)


# ------------------------------------------------------------------ the check

def _repair_commands(root: Path, shown: str, attrs: dict, groups: list) -> dict:
    """Group -> the command that recomputes its damaged batches."""
    try:
        run_estimators = {e["name"] for e in json.loads(attrs.get("estimators", "[]"))}
    except (TypeError, ValueError, KeyError):
        run_estimators = set()
    run = command_line(["shera-dask", "run", "--out", shown, "--resume"])
    out = {"": run}
    for group in groups:
        meta = _meta(root / group) or {}
        gattrs = meta.get("attributes", {})
        name = group.split("/", 1)[1]
        if gattrs.get("source") == "shera-dask measure" or name not in run_estimators:
            out[group] = measure_command(shown, gattrs, name)
        else:
            out[group] = run
    return out


def measure_command(shown: str, group_attrs: dict, name: str) -> str:
    """The ``shera-dask measure`` command that (re)computes group ``measurements/<name>``."""
    try:
        est = json.loads(group_attrs.get("estimator", "{}"))
    except (TypeError, ValueError):
        est = {}
    words = ["shera-dask", "measure", shown, "--estimator", est.get("function") or est.get("name") or name]
    if est.get("function"):
        words += ["--name", name, "--kind", est.get("kind", "distortion")]
        for key, value in (est.get("options") or {}).items():
            words += ["--option", f"{key}={json.dumps(value)}"]
    elif est.get("name", name) != name:
        words += ["--name", name]
    return command_line(words)


def verify_store(path: str | Path, *, deep=True, shown: str | None = None, skip_groups=()) -> StoreReport:
    """Check a store's chunks against their checksums and chunk records (read-only).

    Parameters
    ----------
    path : str or Path
        A shera-dask store.
    deep : bool or callable
        Read every recorded chunk and check its checksum (True), only its presence and
        size (False), or as ``deep(group, array) -> bool`` says per array.
    shown : str, optional
        The store's name in messages (default ``path``).
    skip_groups : collection of str
        Groups not to check (``measurements/<name>`` that the caller recomputes anyway).

    Returns
    -------
    StoreReport

    Raises
    ------
    DataError
        ``path`` is not a shera-dask store.
    """
    root = Path(path)
    shown = str(shown if shown is not None else path)
    if not is_store(root):
        raise DataError(f"{shown!r} is not a shera-dask Zarr store")
    attrs = store_attrs(root)
    report = StoreReport(shown, int(attrs.get(STORE_MARKER, 1)))
    want = deep if callable(deep) else (lambda group, array: bool(deep))
    groups = [measurement_group(n) for n in measurement_groups(root)]
    report.repairs = _repair_commands(root, shown, attrs, groups)
    jobs: list = []   # (group, array, batch, galaxies, file, size, crc, deep)
    for group in [""] + groups:
        if group in skip_groups:
            continue
        done = _check_group(root, group, report, jobs, want)
        if group:
            report.groups[group] = done
        else:
            report.completed, report.batches = done
    if (root / CALIBRATION_GROUP).is_dir() and want(CALIBRATION_GROUP, ""):
        _check_calibration(root, report)
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda job: _check_file(*job[4:]), jobs)) if jobs else []
    for job, result in zip(jobs, results):
        report.chunks += 1
        if result is None:
            if job[7]:
                report.bytes += job[5]
            continue
        problem, detail, read = result
        report.bytes += read
        report.damage.append(Damage(job[0], job[1], job[2], job[3], problem, detail))
    order = {g: k for k, g in enumerate([""] + groups + [MEASUREMENTS_GROUP, CALIBRATION_GROUP])}
    report.damage.sort(key=lambda d: (order.get(d.group, len(order)), d.batch if d.batch is not None else -1,
                                      d.array))
    return report


def _check_group(root: Path, group: str, report: StoreReport, jobs: list, want) -> tuple[int, int]:
    """Queue the chunk checks of one group; returns (complete batches, batches)."""
    prefix = f"{group}/" if group else ""
    gdir = root / group if group else root
    cmeta = _meta(gdir / "completed")
    if cmeta is None:
        return 0, 0
    n_galaxies = int(cmeta["shape"][0])
    batch = int(cmeta["chunk_grid"]["configuration"]["chunk_shape"][0])
    n_batches = -(-n_galaxies // batch)
    names = record_names(root, group)
    if names is None:  # layout 1: no records, no checksums; only chunks that do not decode are found
        done = _completed_batches(root, prefix, n_batches, batch, n_galaxies, group, report)
        _check_legacy(root, group, report, done, batch, n_galaxies)
        return len(done), n_batches
    ndims = {}
    for name in names:
        meta = _meta(gdir / name)
        ndims[name] = len(meta["shape"]) if meta else None
    records_meta = _meta(gdir / CHUNK_RECORDS) or {}
    for array, chunks in (records_meta.get("attributes", {}).get("creation") or {}).items():
        for key, (size, crc) in chunks.items():
            if size > 0:
                jobs.append((group, array, None, None, gdir / array / key, size, crc, want(group, array)))
    done = _completed_batches(root, prefix, n_batches, batch, n_galaxies, group, report)
    for b in done:
        galaxies = (b * batch, min((b + 1) * batch, n_galaxies))
        try:
            row = _raw_row(root, f"{prefix}{CHUNK_RECORDS}/chunks", b)
        except ValueError as exc:
            problem = "missing" if exc.args[0] == "missing" else exc.args[0]
            report.damage.append(Damage(group, CHUNK_RECORDS, b, galaxies, problem,
                                        "the record of what the batch wrote: " + exc.args[1]))
            continue
        for name, (size, crc) in zip(names, row[0]):
            size, crc = int(size), int(crc)
            if size < 0 or ndims[name] is None:
                report.damage.append(Damage(group, name, b, galaxies, "not recorded",
                                            "the batch's record lists no chunk of it"))
            elif size > 0:
                jobs.append((group, name, b, galaxies, root / chunk_key(prefix + name, b, ndims[name]), size, crc,
                             want(group, name)))
    return len(done), n_batches


def _completed_batches(root: Path, prefix: str, n_batches: int, batch: int, n_galaxies: int, group: str,
                       report: StoreReport) -> list[int]:
    """Batches whose ``completed`` flags are all set (a damaged ``completed`` chunk is damage, not complete)."""
    out = []
    raw = raw_chunk_layout(root, f"{prefix}completed") is not None
    values = None
    if not raw:
        try:
            values = np.asarray(zarr.open_array(str(root / prefix / "completed"), mode="r")[:], bool)
        except Exception as exc:  # noqa: BLE001 - any decoding failure is damage
            report.damage.append(Damage(group, "completed", None, None, "unreadable", str(exc)))
            return []
    for b in range(n_batches):
        start, stop = b * batch, min((b + 1) * batch, n_galaxies)
        if values is not None:
            if values[start:stop].all():
                out.append(b)
            continue
        try:
            flags = _raw_row(root, f"{prefix}completed", b)
        except ValueError as exc:
            if exc.args[0] != "missing":   # a missing chunk: the batch never finished
                report.damage.append(Damage(group, "completed", b, (start, stop), exc.args[0], exc.args[1]))
            continue
        if np.asarray(flags[:stop - start], bool).all():
            out.append(b)
    return out


def completed_batches(path: str | Path, group: str = "") -> list[int]:
    """Indices of the batches of ``group`` (``""``: the root) whose ``completed`` flags are all set and decode."""
    root = Path(path)
    prefix = f"{group}/" if group else ""
    meta = _meta(root / prefix / "completed") if group else _meta(root / "completed")
    if meta is None:
        return []
    n, batch = int(meta["shape"][0]), int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])
    return _completed_batches(root, prefix, -(-n // batch), batch, n, group, StoreReport(str(path), 0))


def _check_legacy(root: Path, group: str, report: StoreReport, done: list, batch: int, n_galaxies: int) -> None:
    """Layout 1: every array of the group must decode, batch by batch where the whole array does not."""
    gdir = root / group if group else root
    for child in sorted(p for p in gdir.iterdir() if p.is_dir()):
        meta = _meta(child)
        if not meta or meta.get("node_type") != "array" or child.name == "completed":
            continue
        arr = zarr.open_array(str(child), mode="r")
        try:
            arr[...]
            report.chunks += int(np.prod(arr.cdata_shape))
            continue
        except Exception:  # noqa: BLE001 - find the batch below
            pass
        for b in range(-(-arr.shape[0] // arr.chunks[0]) if arr.ndim else 1):
            start = b * arr.chunks[0]
            try:
                arr[start:start + arr.chunks[0]]
            except Exception as exc:  # noqa: BLE001
                galaxies = (start, min(start + arr.chunks[0], arr.shape[0]))
                is_batch = arr.chunks[0] == batch and arr.shape[0] == n_galaxies
                report.damage.append(Damage(group, child.name, b if is_batch else None, galaxies if is_batch else None,
                                            "unreadable", " ".join(str(exc).split())))


def _check_calibration(root: Path, report: StoreReport) -> None:
    """The ``calibration/*`` fits: every array must decode (its checksums are checked on reading)."""
    base = root / CALIBRATION_GROUP
    for meta_file in sorted(base.rglob("zarr.json")):
        folder = meta_file.parent
        meta = _meta(folder)
        if not meta or meta.get("node_type") != "array":
            continue
        group = folder.parent.relative_to(root).as_posix()
        try:
            zarr.open_array(str(folder), mode="r")[...]
            report.chunks += 1
        except Exception as exc:  # noqa: BLE001
            report.damage.append(Damage(group, folder.name, None, None, "unreadable", " ".join(str(exc).split())))
            report.repairs.setdefault(group, fit_command(report.shown, group))


def fit_command(shown: str, group: str) -> str:
    """The ``shera-dask fit`` command that writes the fit ``calibration/[NAME/]noiseless|noisy`` again."""
    parts = group.split("/")[1:]
    words = ["shera-dask", "fit", shown]
    if len(parts) == 2:
        words += ["--estimator", parts[0]]
    if parts and parts[-1] == "noisy":
        words.append("--noisy")
    return command_line(words)


def require_intact(path: str | Path, *, deep=True, shown: str | None = None, skip_groups=()) -> StoreReport:
    """:func:`verify_store`, raising :class:`StoreDamaged` (its :func:`damage_line`) on damage."""
    report = verify_store(path, deep=deep, shown=shown, skip_groups=skip_groups)
    if report.damage:
        raise StoreDamaged(damage_line(report), report)
    return report


def except_images(group: str, array: str) -> bool:
    """The ``deep`` rule of ``fit`` and ``plot``: the content of every array but the root's images."""
    return bool(group) or array not in IMAGE_ARRAYS
