# Services the test suite needs; sourced by .ci/run (bash), so it defines no `exit` and keeps the
# caller's shell options.
#
# In CI (CI=true) a single-node SLURM is installed and started on localhost and
# SHERA_REQUIRE_SLURM=1 is exported: tests/test_slurm.py then fails, instead of skipping, when
# SLURM is not usable.  Set SHERA_SKIP_SLURM=1 to leave SLURM out (the SLURM test then skips).
# Outside CI nothing is started: run `scripts/slurm-localhost.sh start` by hand.

shera_services_start() {
  local here
  here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
  if [ "${CI:-}" != "true" ] || [ "${SHERA_SKIP_SLURM:-}" = "1" ]; then
    return 0
  fi
  export SHERA_REQUIRE_SLURM=1
  echo "services: starting single-node SLURM on localhost" >&2
  if ! bash "$here/scripts/slurm-localhost.sh" start >&2; then
    # no exit here: the SLURM test reports the failure (SHERA_REQUIRE_SLURM=1)
    echo "services: SLURM failed to start; tests/test_slurm.py will fail" >&2
  fi
}

shera_services_stop() {
  local here
  here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
  if [ "${SHERA_REQUIRE_SLURM:-}" = "1" ]; then
    bash "$here/scripts/slurm-localhost.sh" stop >&2 || true
  fi
}

shera_services_start
