# The bundled run on a SLURM cluster through dask-jobqueue.
#
#   shera-dask run workflows/slurm.yaml
#   shera-dask cluster-script workflows/slurm.yaml          # the job script, nothing submitted
#
# Run it from a login node (the Dask scheduler runs in the shera-dask process there; the workers
# run inside the batch jobs and connect back to it).  Options left out below come from the Dask
# configuration: `jobqueue.slurm` in ~/.config/dask/jobqueue.yaml or DASK_JOBQUEUE__SLURM__*
# environment variables.  See docs/hpc.md.
catalog: bundled
out: shera-slurm.zarr
seed: 20121
batch_size: null          # galaxies per task and Zarr chunk; null: automatic (ceil(n/16) within 4..64)
rotations: [0, 90]
noise: {kind: white, variance: 0.52, realizations: 1}

cluster:
  kind: slurm
  jobs: 4                 # fixed number of jobs; or adaptive: min_jobs: 0, max_jobs: 16
  worker_timeout: 600     # seconds to wait for the first job to start before giving up
  dashboard: true
  options:
    cores: 8              # cores per job
    processes: 8          # Dask worker processes per job (one thread each: the kernels are single threaded)
    memory: 16GB          # per job, shared by its worker processes
    walltime: "01:00:00"
    queue: normal         # SLURM partition (-p)
    account: myproject    # -A; remove if your site has no accounts
    # interface: ib0      # network the workers use to reach the scheduler (default: the first)
    local_directory: $TMPDIR   # node-local scratch for worker spill files
    log_directory: slurm-logs  # one .out/.err per job
    job_script_prologue:
      - module load python/3.11
      - source $HOME/venvs/shera/bin/activate
    job_extra_directives:
      - --constraint=cpu
