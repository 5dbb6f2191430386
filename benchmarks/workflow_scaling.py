"""Scaling of the Dask workflow: galaxies/s with 1 and 2 workers, peak worker memory, paper-scale time.

The bundled real sample (107 galaxies) is repeated to ``--galaxies`` (default 2000) and run
with the default configuration -- deep target, 14 shears x 2 rotations x (noiseless + 1
noisy) = 56 images per galaxy -- on fresh LocalClusters of 1 and 2 worker processes (one
thread each).  Printed:

* throughput (galaxies/s) of the batch computation for each worker count and their ratio
  (target >= 1.9), measured in this process one after the other, and the machine's own ceiling
  for it: two processes doing the workers' numerical work at once (no Dask, no I/O) against one;
* peak resident memory of each worker process (``ru_maxrss``), for the full run and for a
  run of a quarter of the galaxies (target: the same, i.e. flat in catalogue size, < 1 GB);
* the extrapolated wall time of the paper's run, 17,706 galaxies x 56 images, on 2 workers
  (target <= 2 minutes; measured end to end by benchmarks/paper_scale.py), from the
  2-worker throughput.

Timings on a shared machine are noisy (the speed of this 2-core machine drifts by +-15% within
minutes): with ``--repeat R`` (default 2) the three runs are repeated R times, interleaved, and the
fastest run of each configuration is used (every run is printed).

    python benchmarks/workflow_scaling.py [--galaxies 2000] [--repeat 2] [--batch-size K] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
import time
from pathlib import Path

PAPER_GALAXIES = 17_706
BUNDLED = 107


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _cpu_seconds() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _warm(client) -> None:
    """Import the numerical modules on every worker, so that start-up is not timed as work."""
    def load():
        import zarr  # noqa: F401

        import shera_dask.kernel  # noqa: F401
        import shera_dask.measurement.hsm  # noqa: F401
        import shera_dask.noise  # noqa: F401
        import shera_dask.workflow  # noqa: F401
        return True

    client.run(load)


def _galaxy_work(seconds: float) -> tuple:
    """Simulate and measure bundled galaxies (the workers' own work, no Dask, no I/O) for ``seconds``;
    returns (galaxies done, CPU seconds).  One process at a time, or two at once: the machine's
    own ceiling for 2 vs 1 workers."""
    import os
    import warnings

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    warnings.simplefilter("ignore")

    from shera_dask import kernel
    from shera_dask.catalog import open_catalog
    from shera_dask.config import RunConfig
    from shera_dask.measurement.api import measure_arrays

    cfg = RunConfig()
    target = cfg.target_psf()
    jac = kernel.jacobians(cfg.shears, cfg.rotations)
    cat = open_catalog("bundled")
    gals = [cat.galaxy(i) for i in range(0, 100, 5)]
    psf = target.image(41)

    def one(g):
        images = kernel.reconvolve(g.image, g.psf, target, jac, pixel_scale=g.pixel_scale, size=41).images
        measure_arrays(images.reshape(-1, 41, 41), psf, sky_variance=1.0)

    for g in gals[:2]:
        one(g)  # warm: numba caches, plans
    cpu0, t0, done = time.process_time(), time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        one(gals[done % len(gals)])
        done += 1
    return done, time.process_time() - cpu0


def machine_ceiling(seconds: float = 20.0) -> float:
    """Throughput of two processes running :func:`_galaxy_work` at once over one process alone."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        single, _ = pool.apply(_galaxy_work, (seconds,))
    with ctx.Pool(2) as pool:
        pair = pool.map(_galaxy_work, [seconds, seconds])
    return sum(n for n, _ in pair) / single


def one_run(n_galaxies: int, workers: int, batch_size: int, out: Path) -> dict:
    from shera_dask import workflow
    from shera_dask.cluster import open_client
    from shera_dask.config import ClusterConfig, RunConfig

    cfg = RunConfig.from_dict({
        "repeat": math.ceil(n_galaxies / BUNDLED),
        "galaxies": n_galaxies,
        "batch_size": batch_size,
        "out": str(out),
    })
    with open_client(ClusterConfig(workers=workers, dashboard=False), quiet=True) as client:
        _warm(client)
        cpu0 = client.run(_cpu_seconds)
        summary = workflow.run(cfg, client=client, progress=False)
        cpu1 = client.run(_cpu_seconds)
        peaks = sorted(client.run(_peak_rss_mb).values())
    compute = summary.timings["compute"]
    cpu = sum(cpu1[w] - cpu0.get(w, 0.0) for w in cpu1)
    return {
        "galaxies": n_galaxies,
        "workers": workers,
        "images_per_galaxy": summary.n_images,
        "compute_s": compute,
        "total_s": summary.seconds,
        "galaxies_per_s": n_galaxies / compute,
        "peak_worker_rss_mb": peaks,
        "flagged": summary.n_flagged,
        "worker_cpu_s": cpu,
        "cpu_ms_per_galaxy": 1000 * cpu / n_galaxies,
        "worker_utilisation": cpu / (workers * compute),
        "timings": summary.timings,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--galaxies", type=int, default=2000)
    parser.add_argument("--batch-size", type=int, default=None, help="galaxies per task (default: automatic)")
    parser.add_argument("--repeat", type=int, default=2, help="interleaved repetitions; the fastest counts")
    parser.add_argument("--keep", default=None, help="folder for the stores (default: a temporary one, removed)")
    parser.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = parser.parse_args(argv)

    from shera_dask.config import RunConfig

    # one batch size for every run (the automatic one of the full run): worker memory depends on the
    # batch size, so the memory comparison between catalogue lengths must keep it fixed
    batch = args.batch_size or RunConfig().batch_size_for(args.galaxies)
    print(f"batch size {batch} galaxies per task")
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="shera-scaling-"))
    base.mkdir(parents=True, exist_ok=True)
    results, runs = {}, {}
    try:
        for _, (label, n, w) in ((rep, case) for rep in range(max(args.repeat, 1)) for case in (
                ("1 worker", args.galaxies, 1), ("2 workers", args.galaxies, 2),
                ("2 workers, quarter", max(args.galaxies // 4, 1), 2))):
            t = time.perf_counter()
            r = one_run(n, w, batch, base / f"run-{n}-{w}.zarr")
            runs.setdefault(label, []).append(r)
            if label not in results or r["galaxies_per_s"] > results[label]["galaxies_per_s"]:
                results[label] = r
            print(f"{label:>20}: {n} galaxies x {r['images_per_galaxy']} images, compute {r['compute_s']:.1f} s "
                  f"-> {r['galaxies_per_s']:.2f} galaxies/s; peak worker RSS "
                  f"{', '.join(f'{m:.0f}' for m in r['peak_worker_rss_mb'])} MB; worker CPU "
                  f"{r['cpu_ms_per_galaxy']:.0f} ms/galaxy, busy {100 * r['worker_utilisation']:.0f}% "
                  f"(wall {time.perf_counter() - t:.1f} s)", flush=True)
            if not args.keep:
                shutil.rmtree(base / f"run-{n}-{w}.zarr", ignore_errors=True)
    finally:
        if not args.keep:
            shutil.rmtree(base, ignore_errors=True)

    one, two, small = results["1 worker"], results["2 workers"], results["2 workers, quarter"]
    if args.repeat > 1:
        print(f"\nfastest of {args.repeat} runs each: 1 worker {one['galaxies_per_s']:.2f}, 2 workers "
              f"{two['galaxies_per_s']:.2f} galaxies/s")
    speedup = two["galaxies_per_s"] / one["galaxies_per_s"]
    peak = max(max(r["peak_worker_rss_mb"]) for r in runs["2 workers"])
    peak_small = max(max(r["peak_worker_rss_mb"]) for r in runs["2 workers, quarter"])
    paper_s = PAPER_GALAXIES / two["galaxies_per_s"]
    print()
    cpu_speedup = 2 * one["cpu_ms_per_galaxy"] / two["cpu_ms_per_galaxy"]
    ceiling = machine_ceiling()
    print(f"machine ceiling: two processes simulating and measuring at once do {ceiling:.2f}x the work of one "
          f"(no Dask, no I/O: what 2 vs 1 workers can reach on this machine)")
    print(f"speed-up 2 workers / 1 worker: {speedup:.2f}x wall clock (target >= 1.9x); "
          f"{cpu_speedup:.2f}x if each worker had a whole core (CPU time per galaxy "
          f"{one['cpu_ms_per_galaxy']:.0f} vs {two['cpu_ms_per_galaxy']:.0f} ms; workers were busy "
          f"{100 * one['worker_utilisation']:.0f}% / {100 * two['worker_utilisation']:.0f}% of the wall time: "
          f"below 100% means other processes shared the cores)")
    print(f"peak worker memory: {peak:.0f} MB for {two['galaxies']} galaxies, {peak_small:.0f} MB for "
          f"{small['galaxies']} (ratio {peak / peak_small:.2f}; target flat and < 1024 MB)")
    print(f"per galaxy (56 images) on one worker: {1000 / one['galaxies_per_s']:.0f} ms wall, "
          f"{one['cpu_ms_per_galaxy']:.0f} ms CPU")
    paper_cpu_s = PAPER_GALAXIES * two["cpu_ms_per_galaxy"] / 1000 / 2
    print(f"extrapolated paper run ({PAPER_GALAXIES} galaxies x {two['images_per_galaxy']} images, 2 workers): "
          f"{paper_s:.0f} s = {paper_s / 60:.1f} min at the measured throughput, "
          f"{paper_cpu_s / 60:.1f} min with two free cores (an extrapolation; benchmarks/paper_scale.py measures it)")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": runs, "fastest": results, "speedup": speedup, "cpu_speedup": cpu_speedup,
                                               "machine_ceiling": ceiling,
                                               "paper_run_s": paper_s, "paper_run_cpu_s": paper_cpu_s},
                                              indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
