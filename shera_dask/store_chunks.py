"""The store's chunk files: batch writes of whole chunks and the chunk records of what each batch wrote.

Every array a batch writes is chunked one batch long along ``galaxy`` and whole
along the other axes (:mod:`shera_dask.store`), so a batch owns its chunks.
:func:`write_region` writes them: the raw (uncompressed) ones as chunk files
directly, in the bytes zarr writes (:func:`encode_raw_chunk`: zarr's ``bytes``
codec, then the CRC-32C its ``crc32c`` codec appends), the others through zarr's
asynchronous API.  After its chunks a batch writes its row of each group's
``chunk_records`` (:func:`create_chunk_records`): the size and checksum of every
chunk file it wrote, so that a missing or damaged chunk is found
(:mod:`shera_dask.integrity`).  Its ``completed`` flags are written last.
"""

from __future__ import annotations

import asyncio
import json
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import google_crc32c
import numpy as np
import zarr
from zarr.api import asynchronous as azarr
from zarr.codecs import Crc32cCodec
from zarr.core.sync import sync

from .errors import DataError

#: subgroup of every group holding batch arrays (the root, ``measurements/<name>``): what each batch wrote
CHUNK_RECORDS = "chunk_records"
#: its array ``chunks (batch, array, field)`` int64: per batch and array, the chunk file's size and checksum
CHUNK_RECORD_FIELDS = ("bytes", "crc32c")


def create_chunk_records(path: str | Path, group: str, names, n_batches: int) -> None:
    """Create the chunk records of ``group`` (``""``: the root) and record its other arrays' chunks.

    ``<group>/chunk_records/chunks`` is an int64 array ``(batch, array, field)``,
    one chunk per batch (its batch is its only writer, :func:`write_region` with
    ``record=True``): for each of the group's batch arrays ``names`` (the
    ``arrays`` attribute, in that order; the ``completed`` flags are written after
    it and checked by their own checksum) the size in bytes of the chunk file the
    batch wrote and the CRC-32C that file ends with; ``bytes`` 0 where zarr wrote
    no chunk (all fill value), -1 (the fill value) where nothing is recorded.  The
    attribute ``creation`` holds the same for the chunks written now, once, of the
    group's other arrays (coordinates, catalogue columns): ``{array: {chunk key:
    [bytes, crc32c]}}``.  A deleted chunk reads as the fill value, so this is what
    tells a missing chunk from an empty one (:mod:`shera_dask.integrity`).
    """
    root = Path(path)
    names = [n for n in names if n != "completed"]
    node = root / group if group else root
    others = sorted(p.name for p in node.iterdir()
                    if (p / "zarr.json").is_file() and p.name not in (*names, "completed", CHUNK_RECORDS)
                    and json.loads((p / "zarr.json").read_text()).get("node_type") == "array")
    creation = {name: chunk_files(node / name) for name in others}
    where = f"{group}/{CHUNK_RECORDS}" if group else CHUNK_RECORDS
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        records = zarr.create_group(store=str(root), path=where, overwrite=True, attributes={
            "arrays": names, "fields": list(CHUNK_RECORD_FIELDS), "creation": creation,
            "description": "per batch and array: bytes and crc32c of the chunk file the batch wrote "
                           "(bytes 0: no chunk, all fill value; -1: not recorded)"})
        records.create_array("chunks", shape=(n_batches, len(names), len(CHUNK_RECORD_FIELDS)),
                             chunks=(1, len(names), len(CHUNK_RECORD_FIELDS)), dtype="int64", fill_value=-1,
                             compressors=[Crc32cCodec()], dimension_names=("batch", "array", "field"))


def chunk_files(array_dir: Path) -> dict:
    """``{chunk key: [bytes, crc32c]}`` of the chunk files of an array folder (keys relative to it)."""
    out = {}
    base = Path(array_dir) / "c"
    if base.is_dir():
        for file in sorted(base.rglob("*")):
            if file.is_file():
                out[file.relative_to(array_dir).as_posix()] = list(_file_record(file))
    return out


def _file_record(file: Path) -> tuple[int, int]:
    """(bytes, crc32c) of a chunk file: its size and the checksum it ends with ((0, 0) if absent)."""
    try:
        with open(file, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            if size < 4:
                return size, 0
            f.seek(size - 4)
            return size, struct.unpack("<I", f.read(4))[0]
    except FileNotFoundError:
        return 0, 0


#: numpy dtypes of the zarr data types a raw chunk can hold (little-endian on disk)
_RAW_DTYPES = {"float64": "<f8", "float32": "<f4", "uint32": "<u4", "int32": "<i4", "int64": "<i8",
               "bool": "|b1"}
_RAW_LAYOUTS: dict = {}


@dataclass(frozen=True)
class _RawChunks:
    """A regularly chunked zarr v3 array whose chunks are plain little-endian bytes (+ their CRC-32C)."""

    shape: tuple
    chunks: tuple
    dtype: str
    fill: object
    checksum: bool = False

    @property
    def chunk_bytes(self) -> int:
        """Size of a chunk file, checksum included."""
        return int(np.prod(self.chunks)) * np.dtype(self.dtype).itemsize + (4 if self.checksum else 0)


def raw_chunk_layout(path: Path, name: str) -> _RawChunks | None:
    """The layout of array ``name`` if its chunks are raw little-endian bytes, else None (cached per process)."""
    meta_path = path / name / "zarr.json"
    try:
        key = (str(meta_path.resolve()), meta_path.stat().st_mtime_ns)
    except OSError:
        return None
    if key not in _RAW_LAYOUTS:
        layout = None
        try:
            meta = json.loads(meta_path.read_text())
            codecs = [c.get("name") for c in meta.get("codecs", [])]
            checksum = codecs[1:] == ["crc32c"]
            raw = (codecs[:1] == ["bytes"] and (len(codecs) == 1 or checksum)
                   and meta["codecs"][0].get("configuration", {}).get("endian", "little") == "little")
            encoding = meta.get("chunk_key_encoding", {})
            if (raw and meta.get("data_type") in _RAW_DTYPES and not meta.get("storage_transformers")
                    and meta["chunk_grid"]["name"] == "regular" and encoding.get("name") == "default"
                    and encoding.get("configuration", {}).get("separator", "/") == "/"):
                shape = tuple(meta["shape"])
                chunks = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
                fill = meta.get("fill_value")
                fill = np.nan if fill == "NaN" else fill
                if chunks[1:] == shape[1:] and not isinstance(fill, str):  # other encoded fills: zarr's path
                    layout = _RawChunks(shape, chunks, _RAW_DTYPES[meta["data_type"]], fill, checksum)
        except (OSError, ValueError, KeyError, TypeError):
            layout = None
        if len(_RAW_LAYOUTS) > 256:
            _RAW_LAYOUTS.clear()
        _RAW_LAYOUTS[key] = layout
    return _RAW_LAYOUTS[key]


def chunk_key(name: str, index: int, ndim: int) -> str:
    """Key (path in the store) of chunk ``index`` along the first axis of an array chunked whole along the others."""
    return "/".join([name, "c", str(int(index))] + ["0"] * (ndim - 1))


def _raw_parts(layout: _RawChunks, value: np.ndarray) -> tuple[np.ndarray, bytes]:
    """(the chunk's array, its 4 checksum bytes or b"") of ``value``: see :func:`encode_raw_chunk`."""
    chunk = np.full(layout.chunks, layout.fill, dtype=layout.dtype)  # an edge chunk is stored padded
    chunk[:value.shape[0]] = value
    if not layout.checksum:
        return chunk, b""

    return chunk, struct.pack("<I", google_crc32c.value(memoryview(chunk).cast("B")))


def encode_raw_chunk(layout: _RawChunks, value: np.ndarray) -> bytes:
    """The chunk file of ``value`` (the first ``len(value)`` rows of a chunk; an edge chunk is stored padded).

    zarr's ``bytes`` codec (little-endian) and, for a checksummed array, its
    ``crc32c`` codec: the CRC-32C (Castagnoli) of those bytes, 4 bytes little-endian, appended.
    """
    chunk, crc = _raw_parts(layout, value)
    return chunk.tobytes() + crc


def _write_raw_chunk(path: Path, name: str, layout: _RawChunks, start: int,
                     value: np.ndarray) -> tuple[int, int] | None:
    """Write ``value`` as the whole chunk starting at galaxy ``start`` (as :func:`encode_raw_chunk`).

    Returns the chunk file's ``(bytes, crc32c)`` (crc 0 without a checksum), or
    None if ``value`` is not one whole chunk (then nothing is written).
    """
    n = value.shape[0]
    if start % layout.chunks[0] or not (n == layout.chunks[0] or start + n == layout.shape[0]):
        return None
    chunk, crc = _raw_parts(layout, value)
    target = path / chunk_key(name, start // layout.chunks[0], len(layout.shape))
    target.parent.mkdir(parents=True, exist_ok=True)
    # a batch cut short before its `completed` record is written is recomputed, so no atomic rename
    with open(target, "wb") as f:  # the array's buffer and the checksum: no copy of the chunk
        f.write(memoryview(chunk).cast("B"))
        f.write(crc)
    return chunk.nbytes + len(crc), (struct.unpack("<I", crc)[0] if crc else 0)


def record_names(path: Path, group: str) -> list | None:
    """The ``arrays`` a group's chunk records list, or None if the group has no records (a layout-1 store)."""
    meta = path / group / CHUNK_RECORDS / "zarr.json" if group else path / CHUNK_RECORDS / "zarr.json"
    try:
        return list(json.loads(meta.read_text())["attributes"]["arrays"])
    except (OSError, ValueError, KeyError):
        return None


def write_region(path: str | Path, start: int, arrays: Mapping[str, np.ndarray], *, record: bool = False) -> None:
    """Write arrays whose first axis is ``galaxy`` at galaxies ``start:start+len``.

    The caller owns that region's chunks (one batch), so writes never overlap.
    Raw (uncompressed) arrays whose region is one whole chunk are written as
    chunk files directly, checksum included: zarr-python costs ~1 ms per array
    write, ~45 ms per batch, where the files take ~3 ms.  The others go
    concurrently through zarr's asynchronous API.  With ``record`` (a whole
    batch), each group's chunk records (:func:`create_chunk_records`) get the
    batch's row next.  The ``completed`` flags (``completed`` and
    ``<group>/completed``, if given) are written last, after everything else is
    on disk, the groups' before the root's.
    """
    root = Path(path)
    written: dict[str, tuple[int, int]] = {}

    def check(name, value, shape):
        if value.shape[1:] != tuple(shape[1:]) or start + value.shape[0] > shape[0]:
            raise DataError(f"store array {name!r}: batch shape {value.shape} does not fit {tuple(shape)}")

    def written_directly(name) -> bool:
        layout = raw_chunk_layout(root, name)
        if layout is None:
            return False
        value = np.asarray(arrays[name])
        check(name, value, layout.shape)
        done = _write_raw_chunk(root, name, layout, start, value)
        if done is not None:
            written[name] = done
        return done is not None

    async def write_all(names):
        group = await azarr.open_group(store=str(path), mode="r+")

        async def write(name):
            value = np.asarray(arrays[name])
            target = await group.getitem(name)
            check(name, value, target.shape)
            selection = (slice(start, start + value.shape[0]),) + (slice(None),) * (value.ndim - 1)
            await target.setitem(selection, value.astype(target.dtype, copy=False))
            return name, target.chunks

        return await asyncio.gather(*(write(name) for name in names))

    flags = [n for n in arrays if n.rsplit("/", 1)[-1] == "completed"]
    rest = [name for name in arrays if name not in flags and not written_directly(name)]
    if rest:
        for name, chunks in sync(write_all(rest)):
            if start % chunks[0] == 0:
                written[name] = _file_record(root / chunk_key(name, start // chunks[0], len(chunks)))
    if record:
        for group in sorted({n.rpartition("/")[0] for n in arrays if n not in flags}):
            _write_record(root, group, start, written)
    for name in sorted(flags, key=lambda n: n == "completed"):   # the root's last
        if not written_directly(name):
            sync(write_all([name]))


def _write_record(root: Path, group: str, start: int, written: Mapping[str, tuple[int, int]]) -> None:
    """Write batch ``start // batch_size``'s row of ``group``'s chunk records (no records: nothing)."""
    names = record_names(root, group)
    if names is None:
        return
    prefix = f"{group}/" if group else ""
    where = f"{prefix}{CHUNK_RECORDS}/chunks"
    layout = raw_chunk_layout(root, where)
    sample = next((raw_chunk_layout(root, prefix + n) for n in names if raw_chunk_layout(root, prefix + n)), None)
    batch_size = sample.chunks[0] if sample is not None else _array_chunks(root, prefix + names[0])[0]
    if layout is None or start % batch_size:
        raise DataError(f"store {str(root)!r}: cannot record batch at galaxy {start} of group {group or '/'!r}")
    row = np.array([written.get(prefix + n, (-1, 0)) for n in names], np.int64)
    _write_raw_chunk(root, where, layout, start // batch_size, row[None])


def _array_chunks(root: Path, name: str) -> tuple:
    return tuple(json.loads((root / name / "zarr.json").read_text())["chunk_grid"]["configuration"]["chunk_shape"])
