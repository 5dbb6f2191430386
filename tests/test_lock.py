"""The store lock: one writer per store (run, measure, fit that saves), a stale lock taken over, readers free.

The concurrency tests start one writer as a process of its own, wait until it holds the lock (its
pid in the lock file), stop it there (SIGSTOP, so that it cannot finish meanwhile), run a second
writer in this process, which must fail at once naming the first, and let the first go on: the
store is then byte for byte the one a single writer makes.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from shera_dask.cli import main
from shera_dask.lock import StoreLock, StoreLocked, StoreNotWritable, lock_path, store_lock


def _holder(path, **changes):
    content = {"host": socket.gethostname(), "pid": os.getpid(), "since": "2026-12-23T10:00:00+00:00",
               "command": "run", "token": "x", **changes}
    lock_path(path).write_text(json.dumps(content))
    return content


def test_one_holder_and_the_exact_line_for_the_second(tmp_path):
    store = tmp_path / "s.zarr"
    with store_lock(store, "run", shown="s.zarr") as first:
        assert lock_path(store) == tmp_path / ".s.zarr.lock" and lock_path(store).is_file()
        held = json.loads(lock_path(store).read_text())
        assert held["pid"] == os.getpid() and held["host"] == socket.gethostname() and held["command"] == "run"
        with pytest.raises(StoreLocked) as info:
            StoreLock(store, "fit", shown="s.zarr").acquire()
        assert str(info.value) == (f"s.zarr is locked by another shera-dask process (host {held['host']}, "
                                   f"pid {held['pid']}, since {held['since']})")
        assert first.held
    assert sorted(p.name for p in tmp_path.iterdir()) == []        # released: nothing left, no store made
    with store_lock(store, "run"):                                  # and it can be taken again
        pass


def test_a_stale_lock_is_taken_over_with_a_note(tmp_path):
    store = tmp_path / "s.zarr"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _holder(store, pid=dead.pid)
    with pytest.warns(UserWarning, match=rf"took over the lock of shera-dask process {dead.pid} .* no longer running"):
        lock = StoreLock(store, "run").acquire()
    assert json.loads(lock_path(store).read_text())["token"] == lock.token
    lock.release()
    # a pid now used by a process that started later than the lock's holder: stale as well
    from shera_dask.lock import _start_ticks

    _holder(store, start_ticks=_start_ticks(os.getpid()) - 1)
    with pytest.warns(UserWarning, match="took over"):
        StoreLock(store, "run").acquire().release()


def test_a_live_holder_or_another_host_is_never_taken_over(tmp_path):
    from shera_dask.lock import _start_ticks

    store = tmp_path / "s.zarr"
    _holder(store, start_ticks=_start_ticks(os.getpid()))            # this very process: alive
    with pytest.raises(StoreLocked, match=rf"pid {os.getpid()}"):
        StoreLock(store, "run").acquire()
    _holder(store, host="elsewhere.example", pid=1)
    with pytest.raises(StoreLocked, match=r"^.*s\.zarr is locked by another shera-dask process \(host "
                                          r"elsewhere\.example, pid 1, since 2026-12-23T10:00:00\+00:00\)$"):
        StoreLock(store, "run").acquire()
    lock_path(store).write_text("not json")                            # a foreign file: left alone
    with pytest.raises(StoreLocked):
        StoreLock(store, "run").acquire()
    assert lock_path(store).read_text() == "not json"


def test_missing_folders_are_made_and_removed_again(tmp_path):
    store = tmp_path / "a" / "b" / "s.zarr"
    with store_lock(store, "run"):
        assert lock_path(store).is_file()
    assert not (tmp_path / "a").exists()


def test_a_folder_that_cannot_be_written_is_one_error(tmp_path, monkeypatch):
    def read_only(self, *args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(self))

    monkeypatch.setattr(Path, "write_text", read_only)
    with pytest.raises(StoreNotWritable, match=r"cannot write s\.zarr: Read-only file system"):
        StoreLock(tmp_path / "s.zarr", "fit", shown="s.zarr").acquire()


# ---------------------------------------------------------------- two writers at once (acceptance)

SMALL = {"galaxies": 4, "target": {"psf": {"kind": "kolmogorov", "fwhm": 0.8, "scale": 0.2}, "stamp_size": 25},
         "shears": [[0.02, 0.0], [0.0, -0.02]], "rotations": [0, 90],
         "noise": {"kind": "white", "variance": 0.5, "realizations": 1}, "batch_size": 2,
         "cluster": {"kind": "local", "workers": 1, "dashboard": False}}
ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


def tree(path) -> dict:
    """Every file of a store (relative path -> SHA-256 of its bytes)."""
    path = Path(path)
    return {f.relative_to(path).as_posix(): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(path.rglob("*")) if f.is_file()}


def _stopped_holding(args, store: Path):
    """Start ``shera-dask ARGS`` as its own process; return it stopped while it holds ``store``'s lock."""
    proc = subprocess.Popen([sys.executable, "-m", "shera_dask", *args], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        try:
            held = json.loads(lock_path(store).read_text())
        except (OSError, ValueError):
            held = {}
        if held.get("pid") == proc.pid:
            os.kill(proc.pid, signal.SIGSTOP)
            if json.loads(lock_path(store).read_text()).get("pid") == proc.pid:  # still held once stopped
                return proc, held
            os.kill(proc.pid, signal.SIGCONT)
        time.sleep(0.005)
    out, err = proc.communicate(timeout=60)
    raise AssertionError(f"the first writer never held the lock: rc {proc.returncode}\n{err}")


def _second_is_refused(capsys, args, store_arg, held, *, prints_result=False):
    rc = main(args)
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    line = (f"{store_arg} is locked by another shera-dask process (host {held['host']}, pid {held['pid']}, "
            f"since {held['since']})")
    assert rc == 2 and len(lines) == 1 and lines[0].endswith(line), captured.err
    assert bool(captured.out.strip()) == prints_result, captured.out


def _finish(proc):
    os.kill(proc.pid, signal.SIGCONT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished store (4 galaxies, noise, 2 batches), made by the command line as a user would."""
    base = tmp_path_factory.mktemp("lock")
    config = base / "run.yaml"
    config.write_text(yaml.safe_dump(SMALL))
    out = base / "done.zarr"
    subprocess.run([sys.executable, "-m", "shera_dask", "run", str(config), "--out", str(out), "--quiet"],
                   env=ENV, check=True, capture_output=True)
    return config, out


@pytest.mark.slow
def test_two_runs_at_once_one_writes(finished, tmp_path, capsys):
    config, done = finished
    out = tmp_path / "x.zarr"
    reference = {k: v for k, v in tree(done).items()}
    args = ["run", str(config), "--out", str(out), "--quiet"]
    proc, held = _stopped_holding(args, out)
    try:
        _second_is_refused(capsys, args, str(out), held)
    finally:
        _finish(proc)
    # the same bytes as the single run (whose `out` is recorded in its configuration: compared without it)
    got = tree(out)
    assert got.keys() == reference.keys()
    differ = [k for k in got if got[k] != reference[k]]
    assert differ == ["zarr.json"], differ
    attrs = [json.loads((p / "zarr.json").read_text())["attributes"] for p in (out, done)]
    for a in attrs:
        a["config"] = {**json.loads(a["config"]), "out": None}
    assert attrs[0] == attrs[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.zarr"]


@pytest.mark.slow
def test_two_measures_at_once_one_writes(finished, tmp_path, capsys):
    _, done = finished
    single, out = tmp_path / "single.zarr", tmp_path / "x.zarr"
    shutil.copytree(done, single)
    shutil.copytree(done, out)
    assert main(["measure", str(single), "--estimator", "ksb", "--workers", "1", "--quiet"]) == 0
    capsys.readouterr()
    args = ["measure", str(out), "--estimator", "ksb", "--workers", "1", "--quiet"]
    proc, held = _stopped_holding(args, out)
    try:
        _second_is_refused(capsys, args, str(out), held)
    finally:
        _finish(proc)
    assert tree(out) == tree(single)


@pytest.mark.slow
def test_two_fits_at_once_one_writes_the_other_prints_its_result_unsaved(finished, tmp_path, capsys):
    _, done = finished
    single, out = tmp_path / "single.zarr", tmp_path / "x.zarr"
    shutil.copytree(done, single)
    shutil.copytree(done, out)
    fit = ["--r2-min", "0", "--bootstrap", "20", "--json"]
    assert main(["fit", str(single), *fit]) == 0
    capsys.readouterr()
    args = ["fit", str(out), *fit]
    proc, held = _stopped_holding(args, out)
    try:
        rc = main(args)
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert rc == 2 and len(lines) == 1, captured.err
        assert lines[0] == (f"shera-dask fit: error: the result above was not saved in {out}: {out} is locked by "
                            f"another shera-dask process (host {held['host']}, pid {held['pid']}, "
                            f"since {held['since']}); fit again once that process is done to save it, or pass "
                            "--no-save not to")
        assert "m1" in json.loads(captured.out)                        # the result, printed all the same
    finally:
        _finish(proc)
    assert tree(out) == tree(single)


def test_fit_on_a_store_it_cannot_write_prints_the_result_then_one_error(finished, tmp_path, capsys, monkeypatch):
    """A read-only store (here: its folder refuses the lock file) is fitted, printed, and not saved: exit 2."""
    from shera_dask.lock import StoreLock

    _, done = finished
    before = tree(done)

    def read_only(self, content):
        raise self._not_writable(OSError(errno.EROFS, "Read-only file system"))

    monkeypatch.setattr(StoreLock, "_create", read_only)
    rc = main(["fit", str(done), "--r2-min", "0", "--bootstrap", "20"])
    captured = capsys.readouterr()
    assert rc == 2 and "m1" in captured.out and "stored as group" not in captured.out
    assert captured.err.strip() == (f"shera-dask fit: error: the result above was not saved in {done}: cannot write "
                                    f"{done}: Read-only file system (its folder {str(done.parent)!r} takes the lock "
                                    f"file .done.zarr.lock); to save it, fit a copy you can write (`cp -r {done} "
                                    "done-copy.zarr`, then the same fit of done-copy.zarr), or pass --no-save not to")
    assert tree(done) == before
