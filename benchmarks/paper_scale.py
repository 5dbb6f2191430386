"""The paper-scale run, measured: 17,706 galaxies x 56 images through ``shera-dask run`` on 2 workers.

    python benchmarks/paper_scale.py [N] [--workers 2] [--rss-galaxies 2000] [--workdir /tmp]
                                     [--no-resume] [--keep]

1. ``benchmarks/make_catalog.py``'s RealGalaxyCatalog of N galaxies (default 17,706, the
   paper's sample size) is written to a temporary folder (GalSim's multi-file layout, the
   bundled stamps repeated; not timed).
2. ``shera-dask run CONFIG --quiet`` runs it end to end as a user would -- a new process,
   its own LocalCluster of ``--workers`` workers, the default deep-survey target, 14 shears
   x 2 rotations x (noiseless + 1 noisy), every image stored (``store: {images: all}``) --
   and is timed from process start to exit.  The peak resident memory (VmHWM) of every
   worker process is read from /proc while it runs.  Printed: wall time, galaxies/s, peak
   RSS per worker, store size and bytes per galaxy for each ``store.images`` choice (from
   the sizes of the store's arrays), and the m/c table the run printed.
3. Unless ``--no-resume``: the store is moved aside and the same run is started again at
   the same path, killed (SIGKILL to the process and its workers) once ~50% of the galaxies
   are complete, and finished with ``shera-dask run --out STORE --resume``.  Every file of
   the resumed store must equal the first store's byte for byte.
4. With ``--rss-galaxies M`` (default 2000; 0 skips) a run of the first M galaxies gives
   the peak worker RSS at that size, to show that memory does not grow with the run.

The stores and the catalogue live under ``--workdir`` and are deleted at the end (unless
``--keep``).  The last line is::

    paper-scale: N galaxies in T s (R galaxies/s), peak worker RSS X MB, store Y GB, resumed identical: yes|no
"""

from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
PAPER_GALAXIES = 17_706


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _descendants(pid: int) -> list[int]:
    children = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            out.append(c)
            todo.append(c)
    return out


def _peak_rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _is_worker(pid: int) -> bool:
    """A Dask worker process started by the nanny (a multiprocessing child, not its helpers)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
    return "multiprocessing" in cmd and "resource_tracker" not in cmd and "forkserver" not in cmd


class _RssWatcher(threading.Thread):
    """Polls the peak RSS of every worker process below ``pid`` until stopped."""

    def __init__(self, pid: int, every: float = 0.5):
        super().__init__(daemon=True)
        self.pid, self.every, self.peaks = pid, every, {}
        self._stop_event = threading.Event()

    def run(self):
        while not self._stop_event.is_set():
            for child in _descendants(self.pid):
                if child not in self.peaks and not _is_worker(child):
                    continue
                rss = _peak_rss_mb(child)
                if rss is not None:
                    self.peaks[child] = max(self.peaks.get(child, 0.0), rss)
            self._stop_event.wait(self.every)

    def stop(self) -> dict:
        self._stop_event.set()
        self.join()
        return self.peaks


def run_cli(args: list[str], *, kill_at: float | None = None, store: Path | None = None,
            n_galaxies: int = 0) -> dict:
    """Run ``shera-dask ARGS``; with ``kill_at``, SIGKILL it once that fraction of ``store`` is complete."""
    from shera_dask.store import completed_mask

    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "shera_dask", *args], env=_env(), start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watcher = _RssWatcher(proc.pid)
    watcher.start()
    killed_at = None
    if kill_at is not None:
        while proc.poll() is None:
            try:
                done = int(completed_mask(store).sum())
            except Exception:  # noqa: BLE001 - the store is still being created
                done = 0
            if done >= kill_at * n_galaxies:
                os.killpg(proc.pid, signal.SIGKILL)  # the run and its worker processes
                killed_at = done
                break
            time.sleep(0.2)
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    peaks = watcher.stop()
    return {"wall": wall, "rc": proc.returncode, "stdout": out, "stderr": err, "peaks": peaks,
            "killed_at": killed_at}


def _bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _same_files(a: Path, b: Path) -> list[str]:
    """Relative paths whose bytes differ (or exist on one side only)."""
    fa = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    fb = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    differ = sorted(str(p) for p in fa ^ fb)
    differ += sorted(str(p) for p in fa & fb if not filecmp.cmp(a / p, b / p, shallow=False))
    return differ


def _config_file(folder: Path, catalog: Path, out: Path, workers: int, galaxies: int | None = None) -> Path:
    cfg = {"catalog": str(catalog), "out": str(out), "cluster": {"kind": "local", "workers": workers,
                                                                "dashboard": False}}
    if galaxies is not None:
        cfg["galaxies"] = galaxies
    path = folder / f"run_{out.stem}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _calibration_lines(stdout: str) -> list[str]:
    lines = stdout.splitlines()
    for i, line in enumerate(lines):
        if "shear calibration" in line:
            return lines[i:i + 4]
    return ["(no calibration table in the run's output)"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", nargs="?", type=int, default=PAPER_GALAXIES, help="galaxies (default 17,706)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rss-galaxies", type=int, default=2000, help="also measure the peak RSS at this size (0: no)")
    ap.add_argument("--workdir", default="/tmp", help="where the catalogue and the stores go (deleted after)")
    ap.add_argument("--no-resume", action="store_true", help="skip the kill-and-resume check")
    ap.add_argument("--keep", action="store_true", help="keep the catalogue and stores")
    args = ap.parse_args(argv)
    from make_catalog import write_catalog

    tmp = Path(tempfile.mkdtemp(prefix="shera-paper-scale-", dir=args.workdir))
    try:
        print(f"paper-scale run: {args.n} galaxies, {args.workers} workers, in {tmp}; "
              f"load average {os.getloadavg()[0]:.2f} at start ({os.cpu_count()} CPUs)", flush=True)
        t = time.perf_counter()
        catalog = write_catalog(args.n, tmp / "catalog")
        print(f"  catalogue written in {time.perf_counter() - t:.0f} s ({_bytes(tmp / 'catalog') / 1e6:.0f} MB, "
              f"{len(list((tmp / 'catalog').glob('real_galaxy_images_*')))} image files)", flush=True)

        store = tmp / "paper.zarr"
        first = run_cli(["run", str(_config_file(tmp, catalog, store, args.workers)), "--quiet"])
        if first["rc"] != 0:
            print(first["stdout"], first["stderr"], sep="\n")
            raise SystemExit(f"the run failed (exit status {first['rc']})")
        wall = first["wall"]
        rss = max(first["peaks"].values(), default=float("nan"))
        size = _bytes(store)
        print(f"  run: {wall:.1f} s wall, {args.n / wall:.1f} galaxies/s "
              f"({args.n * 56 / wall:.0f} images/s), load average {os.getloadavg()[0]:.2f} at the end")
        print("  peak RSS per worker: " + ", ".join(f"{v:.0f} MB" for v in sorted(first["peaks"].values())))
        noisy, noiseless = _bytes(store / "noisy"), _bytes(store / "noiseless")
        print(f"  store: {size / 1e9:.2f} GB on disk; bytes per galaxy by store.images: "
              f"all {size / args.n / 1e3:.0f} kB, noiseless {(size - noisy) / args.n / 1e3:.0f} kB, "
              f"none {(size - noisy - noiseless) / args.n / 1e3:.1f} kB")
        for line in _calibration_lines(first["stdout"]):
            print("  " + line.strip())

        if args.rss_galaxies and args.rss_galaxies < args.n:
            small = tmp / "small.zarr"
            r = run_cli(["run", str(_config_file(tmp, catalog, small, args.workers, args.rss_galaxies)), "--quiet"])
            print(f"  {args.rss_galaxies} galaxies: {r['wall']:.1f} s, peak RSS per worker: "
                  + ", ".join(f"{v:.0f} MB" for v in sorted(r["peaks"].values())), flush=True)
            shutil.rmtree(small, ignore_errors=True)

        identical = "no"
        if not args.no_resume:
            kept = tmp / "paper-first.zarr"
            store.rename(kept)
            cfg = _config_file(tmp, catalog, store, args.workers)
            killed = run_cli(["run", str(cfg), "--quiet"], kill_at=0.5, store=store, n_galaxies=args.n)
            if killed["killed_at"] is None:
                print("  the second run finished before it could be killed")
            else:
                resumed = run_cli(["run", "--out", str(store), "--resume", "--quiet"])
                differ = _same_files(kept, store) if resumed["rc"] == 0 else ["(resume failed)"]
                identical = "yes" if not differ else "no"
                print(f"  killed at {killed['killed_at']}/{args.n} galaxies complete after {killed['wall']:.1f} s; "
                      f"resumed in {resumed['wall']:.1f} s (exit {resumed['rc']}); files differing from the "
                      f"first store: {len(differ)}" + (f" ({', '.join(differ[:5])})" if differ else ""))
        print(f"paper-scale: {args.n} galaxies in {wall:.1f} s ({args.n / wall:.1f} galaxies/s), "
              f"peak worker RSS {rss:.0f} MB, store {size / 1e9:.2f} GB, resumed identical: {identical}")
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
