# The bundled run on a PBS Pro / Torque cluster through dask-jobqueue.
#
#   shera-dask run workflows/pbs.yaml
#   shera-dask cluster-script workflows/pbs.yaml           # the job script, nothing submitted
#
# Options left out come from `jobqueue.pbs` in ~/.config/dask/jobqueue.yaml or
# DASK_JOBQUEUE__PBS__* environment variables.  See docs/hpc.md.
catalog: bundled
out: shera-pbs.zarr
seed: 20121
batch_size: null          # galaxies per task and Zarr chunk; null: automatic (ceil(n/16) within 4..64)
rotations: [0, 90]
noise: {kind: white, variance: 0.52, realizations: 1}

cluster:
  kind: pbs
  min_jobs: 0             # adaptive: jobs are submitted while there is work, released when idle
  max_jobs: 8
  worker_timeout: 900
  options:
    cores: 12
    processes: 12
    memory: 24GB
    walltime: "02:00:00"
    queue: workq
    account: myproject    # PBS -A
    # resource_spec: select=1:ncpus=12:mem=24GB   # override the generated -l select=... line
    local_directory: $TMPDIR
    log_directory: pbs-logs
    job_script_prologue:
      - module load python/3.11
      - source $HOME/venvs/shera/bin/activate
    job_extra_directives:
      - -l place=scatter
