"""Start-up cost of a new process: ``--help``, a one-galaxy ``simulate``, the first ``measure()``.

Every Dask worker, SLURM job and command-line call starts a fresh Python process, so what
the first call costs matters as much as the steady state.  Each case below runs in a new
process ``--repeat`` times (default 5) and the fastest wall time is kept (the machine is
shared; the fastest run is the least disturbed one).  Printed, in seconds:

* ``python -c pass`` and ``python -c "import numpy"`` (the baseline the targets are relative to);
* ``shera-dask --help`` (target <= 0.3 s);
* ``shera-dask simulate`` of one bundled COSMOS galaxy to FITS, and its excess over the
  baseline (target <= 1 s);
* a new process that imports numpy, then ``shera_dask.measure`` and measures 56 stamps of
  41 x 41 pixels once; its excess over the baseline (target <= 1 s), with the split
  import / first call / second call measured inside that process;
* the same split for ``simulate()`` (import / first call / second call);
* a local cluster of 2 workers: seconds from start to connected, and until the workers are
  warm (:func:`shera_dask.workflow.warm_up`), and the first batch of a small run.

    python benchmarks/startup.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COSMOS = ROOT / "shera_dask" / "data" / "cosmos"

MEASURE_CHILD = r"""
import json, time
t0 = time.perf_counter()
import numpy as np
t1 = time.perf_counter()
from shera_dask import measure
t2 = time.perf_counter()
y, x = np.mgrid[:41, :41] - 20.0
psf = np.exp(-(x**2 + y**2) / 6.0)
rng = np.random.default_rng(1)
images = np.exp(-(x**2 + 0.7 * y**2) / 10.0) * 100 + rng.normal(size=(56, 41, 41))
t3 = time.perf_counter()
measure(images, psf, sky_variance=1.0)
t4 = time.perf_counter()
measure(images, psf, sky_variance=1.0)
t5 = time.perf_counter()
print(json.dumps({"numpy": t1 - t0, "import": t2 - t1, "first": t4 - t3, "second": t5 - t4}))
"""

SIMULATE_CHILD = r"""
import json, time
t0 = time.perf_counter()
import numpy as np
from shera_dask.catalog import read_stamp
t1 = time.perf_counter()
from shera_dask import simulate
from shera_dask.psf import KolmogorovPSF
t2 = time.perf_counter()
image = read_stamp("{image}", 0)
psf = read_stamp("{psf}", 0)
target = KolmogorovPSF(0.8, 0.2)
t3 = time.perf_counter()
simulate(image, psf, target, pixel_scale=0.03, target_scale=0.2, shears=[(0.02, 0.0)], rotations=[0.0])
t4 = time.perf_counter()
simulate(image, psf, target, pixel_scale=0.03, target_scale=0.2, shears=[(0.02, 0.0)], rotations=[0.0])
t5 = time.perf_counter()
print(json.dumps({{"numpy+fits": t1 - t0, "import": t2 - t1, "first": t4 - t3, "second": t5 - t4}}))
"""


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def wall(cmd: list[str], repeat: int) -> tuple[float, str]:
    """Fastest wall time of ``repeat`` runs of ``cmd`` (s) and the last run's stdout."""
    best, out = float("inf"), ""
    for _ in range(repeat):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, check=True)
        best = min(best, time.perf_counter() - t0)
        out = proc.stdout
    return best, out


def phases(code: str, repeat: int) -> dict:
    """Per-phase minimum over ``repeat`` new processes of the timings a child script prints."""
    best: dict = {}
    for _ in range(repeat):
        out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True,
                             check=True).stdout
        for k, v in json.loads(out.strip().splitlines()[-1]).items():
            best[k] = min(best.get(k, float("inf")), v)
    return best


def cluster_warm_up() -> dict:
    """Seconds to a connected 2-worker LocalCluster, to warm workers, and a 32-galaxy run's phases."""
    from shera_dask import workflow
    from shera_dask.cluster import open_client
    from shera_dask.config import ClusterConfig, RunConfig

    t0 = time.perf_counter()
    with open_client(ClusterConfig(workers=2, dashboard=False), quiet=True) as client:
        t1 = time.perf_counter()
        workflow.warm_up(client, RunConfig().to_json())
        t2 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir="/tmp") as tmp:
        cfg = RunConfig.from_dict({"galaxies": 32, "batch_size": 16, "out": str(Path(tmp) / "s.zarr")})
        t3 = time.perf_counter()
        summary = workflow.run(cfg, progress=False)
        t4 = time.perf_counter()
    return {"connected": t1 - t0, "warm": t2 - t0, "run_32": t4 - t3, "run_phases": summary.timings}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    py = sys.executable
    r = args.repeat
    print(f"start-up, fastest of {r} new processes (seconds); load average {os.getloadavg()[0]:.2f}")
    bare, _ = wall([py, "-c", "pass"], r)
    base, _ = wall([py, "-c", "import numpy"], r)
    print(f"  python -c pass                      {bare:6.3f}")
    print(f"  python -c 'import numpy' (baseline) {base:6.3f}")
    helps, _ = wall([py, "-m", "shera_dask", "--help"], r)
    print(f"  shera-dask --help                   {helps:6.3f}   (target <= 0.3)")
    with tempfile.TemporaryDirectory(dir="/tmp") as tmp:
        sim, _ = wall([py, "-W", "ignore", "-m", "shera_dask", "simulate",
                       "--image", f"{COSMOS / 'real_galaxy_images_extension.fits'}:0",
                       "--psf", f"{COSMOS / 'real_galaxy_PSF_images_extension.fits'}:0",
                       "--pixel-scale", "0.03", "--target-psf", "kolmogorov:0.8", "--target-scale", "0.2",
                       "--g1", "0.02", "--out", str(Path(tmp) / "g.fits")], r)
    print(f"  shera-dask simulate (one galaxy)    {sim:6.3f}   baseline + {sim - base:.3f} (target <= 1)")
    m_wall, _ = wall([py, "-c", MEASURE_CHILD], r)
    m = phases(MEASURE_CHILD, r)
    print(f"  new process, first measure()        {m_wall:6.3f}   baseline + {m_wall - base:.3f} (target <= 1)")
    print(f"    inside: import shera_dask.measure {m['import']:.3f}, first call {m['first']:.3f}, "
          f"second call {m['second']:.4f} (56 stamps of 41 px)")
    s = phases(SIMULATE_CHILD.format(image=COSMOS / "real_galaxy_images_extension.fits",
                                     psf=COSMOS / "real_galaxy_PSF_images_extension.fits"), r)
    print(f"    simulate(): numpy + FITS reader {s['numpy+fits']:.3f}, import {s['import']:.3f}, "
          f"first call {s['first']:.3f}, second call {s['second']:.4f}")
    c = cluster_warm_up()
    ph = c["run_phases"]
    print(f"  LocalCluster(2 workers): connected {c['connected']:.2f} s, workers warm {c['warm']:.2f} s after start")
    print(f"  32-galaxy run, new cluster: {c['run_32']:.2f} s (plan {ph['plan']:.2f}, compute incl. cluster start "
          f"{ph['compute']:.2f}, finalize {ph['finalize']:.2f}, calibration {ph['calibration']:.2f})")
    print(f"startup: --help {helps:.3f} s, simulate +{sim - base:.3f} s, first measure() +{m_wall - base:.3f} s "
          f"over import numpy ({base:.3f} s)")


if __name__ == "__main__":
    main()
