"""`run --overwrite`: the old store stays untouched in place until its replacement, built beside it in
`.X.new`, is complete; an interruption or a failure says where each store is and how to finish or discard
the replacement; nothing is left behind after the swap."""

from __future__ import annotations

import json
import os
import random
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from shera_dask import workflow
from shera_dask.cli import build_parser, main
from shera_dask.commands.run import config_from_args
from shera_dask.config import RunConfig
from shera_dask.errors import ConfigError, DataError
from shera_dask.replacement import NothingToResume, plan_output, prepare_output, replacement_path, trash_path
from shera_dask.store import StoreLayout, create_store, is_store
from shera_dask.store_chunks import write_region

from run_configs import SMALL
from test_lock import tree


def _layout(n=4):
    return StoreLayout(ids=np.arange(n, dtype=np.int64), shears=np.array([[0.02, 0.0]]), rotations=np.array([0.0]),
                       realizations=0, stamp_size=9, batch_size=2)


def test_prepare_output_rules(tmp_path):
    assert prepare_output(tmp_path / "new.zarr") == "create"
    (tmp_path / "empty").mkdir()
    assert prepare_output(tmp_path / "empty") == "create"
    other = tmp_path / "other"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    # a folder that is not a store: one line whatever was asked for, suggesting no flag that is refused
    lines = set()
    for flags in ({}, {"overwrite": True}, {"resume": True}):
        with pytest.raises(ConfigError) as info:
            prepare_output(other, **flags)
        lines.add(str(info.value))
    assert lines == {f"output path {str(other)!r} exists and is not a shera-dask Zarr store (it is never resumed "
                     "or replaced): choose another --out, or move it away yourself"}
    assert (other / "precious.txt").exists()
    with pytest.raises(NothingToResume, match=r"nothing to resume: .*new\.zarr' does not exist"):
        prepare_output(tmp_path / "new.zarr", resume=True)
    with pytest.raises(NothingToResume, match="is an empty folder"):
        prepare_output(tmp_path / "empty", resume=True)
    store = tmp_path / "s.zarr"
    create_store(store, _layout())
    with pytest.raises(ConfigError, match="exists and is not empty"):
        prepare_output(store)
    assert prepare_output(store, resume=True) == "resume"
    assert prepare_output(store, overwrite=True) == "overwrite" and is_store(store)
    # --overwrite --resume continues a replacement, and only that
    with pytest.raises(ConfigError, match=r"no replacement of .*s\.zarr.* is under way "
                                          r"\(no \.s\.zarr\.new beside it\)"):
        prepare_output(store, resume=True, overwrite=True)
    create_store(replacement_path(store), _layout())
    assert prepare_output(store, resume=True, overwrite=True) == "continue"
    plan = plan_output(store, overwrite=True, shown="s.zarr")
    assert (plan.build, plan.shown_build) == (tmp_path / ".s.zarr.new", ".s.zarr.new") and plan.replacing


def test_a_swap_cut_short_is_completed_or_undone(tmp_path):
    """A process killed between the swap's renames (Ctrl-C cannot do it) leaves states the next writer settles."""
    store, old, new = tmp_path / "s.zarr", trash_path(tmp_path / "s.zarr"), replacement_path(tmp_path / "s.zarr")
    create_store(store, _layout(4))
    store.rename(old)                                      # killed after the first rename ...
    create_store(new, _layout(2))
    write_region(new, 0, {"completed": np.ones(2, bool)})  # ... of a complete replacement
    with pytest.warns(UserWarning, match="completed the swap"):
        plan_output(store, resume=True)
    assert is_store(store) and not old.exists() and not new.exists()
    assert json.loads((store / "completed" / "zarr.json").read_text())["shape"] == [2]
    store.rename(old)                                      # no complete replacement: the old store goes back
    with pytest.warns(UserWarning, match="moved the old store back"):
        plan_output(store, resume=True)
    assert is_store(store) and not old.exists()
    create_store(old, _layout(4))                          # killed while deleting the old store
    with pytest.warns(UserWarning, match="deleted .s.zarr.old"):
        plan_output(store, resume=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.zarr"]


def test_a_failed_replacement_keeps_both_stores_and_says_how_to_finish_or_discard(tmp_path, client, capsys,
                                                                                  monkeypatch):
    out = tmp_path / "x.zarr"
    workflow.run(RunConfig.from_dict({**SMALL, "out": str(out)}), client=client, progress=False)
    old = tree(out)
    config = tmp_path / "new.yaml"
    config.write_text(yaml.safe_dump({**SMALL, "seed": 3}))
    real = workflow.job.compute_batches

    def fails_after_one_batch(client, function, todo, *args, **kwargs):
        real(client, function, todo[:1], *args, **kwargs)
        raise DataError("disk full")

    monkeypatch.setattr(workflow.job, "compute_batches", fails_after_one_batch)
    words = ["run", str(config), "--out", str(out), "--cluster", client.scheduler.address, "--quiet"]
    assert main([*words, "--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    fresh = str(replacement_path(out))
    finish = shlex.join(["shera-dask", *words, "--overwrite", "--resume"])
    assert err == [f"shera-dask run: error: disk full; the old store {out} is untouched; the unfinished replacement "
                   f"is {fresh}: finish it with `{finish}`, or discard it with `rm -r {fresh}`"]
    assert tree(out) == old and is_store(fresh)
    monkeypatch.undo()
    assert main(shlex.split(finish)[1:]) == 0                # the command it gave finishes the replacement
    single = tmp_path / "single"
    single.mkdir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.yaml", "single", "x.zarr"]
    summary = workflow.run(RunConfig.from_dict({**SMALL, "seed": 3, "out": str(single / "x.zarr")}), client=client,
                           progress=False)
    assert summary.n_computed == 2
    done, ref = tree(out), tree(single / "x.zarr")
    assert [k for k in done if done[k] != ref[k]] == ["zarr.json"]     # only the recorded `out` differs


def test_the_replacement_lists_the_groups_it_drops(tmp_path, client, capsys):
    from shera_dask.remeasure import measure_store

    out = tmp_path / "x.zarr"
    workflow.run(RunConfig.from_dict({**SMALL, "out": str(out)}), client=client, progress=False)
    measure_store(out, "ksb", client=client, progress=False)
    assert main(["fit", str(out), "--r2-min", "0", "--bootstrap", "5"]) == 0
    assert main(["fit", str(out), "--estimator", "ksb", "--r2-min", "0", "--bootstrap", "5"]) == 0
    capsys.readouterr()
    config = tmp_path / "new.yaml"
    config.write_text(yaml.safe_dump(SMALL))
    assert main(["run", str(config), "--out", str(out), "--cluster", client.scheduler.address, "--overwrite",
                 "--quiet"]) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if ": note:" in line]
    assert notes == [f"shera-dask run: note: the replacement of {out} will not have the old store's measurements/ksb, "
                     "calibration/ksb/noiseless, calibration/noiseless (the old store stays untouched until the new "
                     "one is complete)"]
    assert not (out / "measurements" / "ksb").exists() and not (out / "calibration").exists()


# ---------------------------------------------------------------- Ctrl-C at ten moments (acceptance)

ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


class _Stderr:
    """Collects a process's stderr in a thread, so that the test can wait for a line without blocking."""

    def __init__(self, proc):
        self.text = ""
        self._thread = threading.Thread(target=self._read, args=(proc.stderr,), daemon=True)
        self._thread.start()

    def _read(self, stream):
        for chunk in iter(lambda: stream.read(1), ""):
            self.text += chunk

    def join(self):
        self._thread.join(timeout=30)


def _wait_for(proc, reached, what):
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if reached():
            return
        time.sleep(0.002)
    raise AssertionError(f"the run ended (rc {proc.returncode}) before {what}")


@pytest.mark.slow
def test_ctrl_c_at_ten_moments_never_touches_the_old_store(tmp_path, client):
    """SIGINT to the whole process group of `run --overwrite` at ten moments, each an event of the run (a
    stage line, the replacement's creation, the k-th of 8 batches done), in a random order: the old store
    (with a `measure` group and two fits) is byte for byte the same afterwards; the command the message
    gives then makes the store an uninterrupted replacement makes, and leaves nothing beside it."""
    from shera_dask.remeasure import measure_store

    new = {**SMALL, "galaxies": 8, "batch_size": 1, "seed": 7,
           "cluster": {"kind": "local", "workers": 1, "dashboard": False}}
    config = tmp_path / "run.yaml"
    config.write_text(yaml.safe_dump(new))
    out = tmp_path / "x.zarr"
    workflow.run(RunConfig.from_dict({**SMALL, "out": str(out)}), client=client, progress=False)
    measure_store(out, "ksb", client=client, progress=False)
    assert main(["fit", str(out), "--r2-min", "0", "--bootstrap", "5"]) == 0
    backup = tmp_path / "backup"
    shutil.copytree(out, backup / "x.zarr")
    old = tree(out)
    with pytest.warns(UserWarning, match="will not have the old store's measurements/ksb, calibration/noiseless"):
        workflow.run(RunConfig.from_dict({**new, "out": str(out)}), overwrite=True, client=client, progress=False)
    uninterrupted = tree(out)
    fresh = replacement_path(out)

    def restore():
        shutil.rmtree(out)
        shutil.copytree(backup / "x.zarr", out)
        assert tree(out) == old

    restore()
    moments = [("stage", "opening the catalogue"), ("stage", "8 galaxies in 8 batch(es)"), ("created", None),
               *(("batch", k) for k in range(7))]
    random.Random(24).shuffle(moments)
    for kind, which in moments:
        proc = subprocess.Popen([sys.executable, "-m", "shera_dask", "run", str(config), "--out", str(out),
                                 "--overwrite"], env=ENV, start_new_session=True, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        err = _Stderr(proc)
        try:
            if kind == "stage":
                _wait_for(proc, lambda: f"shera-dask: {which}" in err.text, which)
            elif kind == "created":
                _wait_for(proc, lambda: (fresh / "chunk_records" / "zarr.json").is_file(), "the replacement")
            else:
                _wait_for(proc, lambda: (fresh / "completed" / "c" / str(which)).is_file(), f"batch {which}")
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        err.join()
        moment = f"{kind} {which}"
        assert proc.returncode == 130, (moment, err.text)
        # none from this process; a worker process the cluster is still spawning when SIGINT reaches the
        # whole process group dies in multiprocessing's start-up code with its own traceback (not ours)
        assert err.text.count("Traceback") == err.text.count("in spawn_main"), (moment, err.text)
        assert tree(out) == old, moment                                      # the old store: untouched
        last = err.text.strip().splitlines()[-1]
        assert last.startswith("shera-dask run: interrupted; ") and last.count("`") in (2, 4), (moment, last)
        command = shlex.split(last.split("`")[1])
        words = ["shera-dask", "run", str(config), "--out", str(out)]
        if fresh.exists():
            finish = shlex.join(words + ["--overwrite", "--resume"])
            assert last == (f"shera-dask run: interrupted; the old store {out} is untouched; the unfinished "
                            f"replacement is {fresh}: finish it with `{finish}`, or discard it with "
                            f"`rm -r {fresh}`"), moment
        else:
            assert command == words + ["--overwrite"], (moment, last)
        # the command it gives (run here on this test's cluster) finishes the replacement
        args = build_parser().parse_args(command[1:])
        done = len(list((fresh / "completed" / "c").glob("*"))) if fresh.exists() else None
        print(f"{moment}: {'replacement with %d of 8 batches' % done if done is not None else 'no replacement'}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the groups the replacement drops, listed again
            workflow.run(config_from_args(args), resume=args.resume, overwrite=args.overwrite, client=client,
                         progress=False)
        assert tree(out) == uninterrupted, moment
        assert sorted(p.name for p in tmp_path.iterdir()) == ["backup", "run.yaml", "x.zarr"], moment
        restore()
