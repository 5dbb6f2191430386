#!/usr/bin/env bash
# A single-node SLURM (munged + slurmctld + slurmd) on localhost, without systemd.
#
#   scripts/slurm-localhost.sh start    install if needed, configure, start; waits until the node is idle
#   scripts/slurm-localhost.sh status   exit 0 and print the node state when SLURM answers, exit 1 otherwise
#   scripts/slurm-localhost.sh stop     stop the three daemons by their pid files (never by name)
#
# Every verb is idempotent.  Needs root and Debian/Ubuntu packages (installed with apt-get on first
# start).  This is a test fixture for tests/test_slurm.py, not a production SLURM: it writes
# /etc/slurm/slurm.conf for one node reachable only on 127.0.0.1, with no cgroups and no accounting.
# Environment: SLURM_PARTITION (default "debug").
set -euo pipefail

PARTITION="${SLURM_PARTITION:-debug}"
NODE="$(hostname -s)"
CONF=/etc/slurm/slurm.conf
LOGDIR=/var/log/slurm
PIDFILES=(/run/slurmd.pid /run/slurmctld.pid /run/munge/munged.pid)

log() { echo "slurm-localhost: $*" >&2; }

# A pid file is trusted only if it names a live process whose command matches the file's name
# (slurmd.pid -> slurmd): a stale file whose pid was recycled is neither trusted nor killed.
pid_alive() {
  local pid; [ -s "$1" ] || return 1; pid="$(cat "$1")"
  [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$(basename "$1" .pid)" ]
}

stop_pidfile() {  # TERM one daemon by its pid file, KILL after 10 s
  local pf="$1" pid
  if pid_alive "$pf"; then
    pid="$(cat "$pf")"; kill "$pid" 2>/dev/null || true
    for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    if kill -0 "$pid" 2>/dev/null; then kill -9 "$pid" || true; fi
  fi
  rm -f "$pf"
}

node_state() { sinfo -h -n "$NODE" -o %t 2>/dev/null | head -1; }

do_stop() {
  # cancel what is left so that no job outlives its slurmd
  if pid_alive /run/slurmctld.pid && command -v scancel >/dev/null; then scancel --full --quiet -u root 2>/dev/null || true; fi
  for pf in "${PIDFILES[@]}"; do stop_pidfile "$pf"; done
  echo "slurm stopped"
}

do_status() {
  local st
  if ! command -v sinfo >/dev/null; then echo "slurm not installed"; return 1; fi
  for pf in "${PIDFILES[@]}"; do
    if ! pid_alive "$pf"; then echo "slurm not running ($(basename "$pf" .pid) down)"; return 1; fi
  done
  st="$(node_state)"
  case "$st" in
    idle|mix|alloc|comp) echo "slurm running (node=$NODE partition=$PARTITION state=$st)" ;;
    *) echo "slurm daemons up but node state is '${st:-unknown}'"; return 1 ;;
  esac
}

install_packages() {
  if command -v slurmctld >/dev/null && command -v slurmd >/dev/null \
     && command -v sinfo >/dev/null && command -v munged >/dev/null; then return; fi
  [ "$(id -u)" = 0 ] || { log "installing SLURM needs root"; exit 1; }
  log "installing slurmctld slurmd slurm-client munge"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null
}

start_munge() {
  # munged refuses to run as root with its default log file: run it as user munge
  if [ ! -s /etc/munge/munge.key ]; then
    mkdir -p /etc/munge
    dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none
  fi
  chown munge:munge /etc/munge /etc/munge/munge.key; chmod 700 /etc/munge; chmod 400 /etc/munge/munge.key
  install -d -o munge -g munge -m 0755 /run/munge
  install -d -o munge -g munge -m 0711 /var/lib/munge
  install -d -o munge -g munge -m 0700 /var/log/munge
  chown -R munge:munge /var/lib/munge /var/log/munge
  if ! pid_alive /run/munge/munged.pid; then
    rm -f /run/munge/munged.pid /run/munge/munge.socket.2*
    runuser -u munge -- /usr/sbin/munged
  fi
  for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && return; sleep 0.1; done
  munge -n | unmunge >/dev/null   # fails loudly
}

write_conf() {  # sets CONF_CHANGED
  # the node's topology exactly as slurmd sees it (a mismatch drains the node), and RealMemory at
  # 90% of the measured value (a value above the real one drains it too)
  local hw mem_mb real_mb
  hw="$(/usr/sbin/slurmd -C | head -1 | tr ' ' '\n' \
        | grep -E '^(CPUs|Boards|SocketsPerBoard|CoresPerSocket|ThreadsPerCore)=' | tr '\n' ' ')"
  mem_mb=$(/usr/sbin/slurmd -C | head -1 | tr ' ' '\n' | sed -n 's/^RealMemory=//p')
  real_mb=$(( mem_mb * 90 / 100 ))
  mkdir -p /etc/slurm "$LOGDIR" /var/spool/slurmctld /var/spool/slurmd
  cat > "$CONF.new" <<CONF
# written by shera-dask scripts/slurm-localhost.sh: one node, loopback only
ClusterName=localtest
SlurmctldHost=${NODE}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
SlurmctldPort=6817
SlurmdPort=6818
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=${LOGDIR}/slurmctld.log
SlurmdLogFile=${LOGDIR}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
SwitchType=switch/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MinJobAge=2
KillWait=5
InactiveLimit=0
Waittime=0
SlurmctldTimeout=30
SlurmdTimeout=60
SchedulerParameters=sched_interval=2
NodeName=${NODE} NodeAddr=127.0.0.1 NodeHostname=${NODE} ${hw}RealMemory=${real_mb} State=UNKNOWN
PartitionName=${PARTITION} Nodes=${NODE} Default=YES MaxTime=INFINITE State=UP
CONF
  if ! cmp -s "$CONF.new" "$CONF"; then mv "$CONF.new" "$CONF"; CONF_CHANGED=1; else rm -f "$CONF.new"; CONF_CHANGED=0; fi
  chmod 644 "$CONF"
  # slurmd finds its NodeName from the short hostname: it must resolve locally
  getent hosts "$NODE" >/dev/null || echo "127.0.0.1 $NODE" >> /etc/hosts
}

do_start() {
  local st
  install_packages
  start_munge
  write_conf
  if [ "$CONF_CHANGED" = 1 ]; then stop_pidfile /run/slurmd.pid; stop_pidfile /run/slurmctld.pid; fi
  # both daemonize themselves and write their pid files
  if ! pid_alive /run/slurmctld.pid; then /usr/sbin/slurmctld -c; fi
  for _ in $(seq 100); do scontrol ping 2>/dev/null | grep -q UP && break; sleep 0.2; done
  if ! pid_alive /run/slurmd.pid; then /usr/sbin/slurmd; fi
  for _ in $(seq 150); do
    st="$(node_state)"
    case "$st" in
      idle|mix|alloc) break ;;
      down*|drain*) scontrol update nodename="$NODE" state=resume 2>/dev/null || true ;;
    esac
    sleep 0.2
  done
  st="$(node_state)"
  case "$st" in
    idle|mix|alloc) echo "slurm ready (node=$NODE partition=$PARTITION state=$st)" ;;
    *) log "NOT ready: node state '${st:-unknown}'"
       tail -20 "$LOGDIR/slurmctld.log" "$LOGDIR/slurmd.log" >&2 || true
       exit 1 ;;
  esac
}

case "${1:-}" in
  start) do_start ;;
  stop) do_stop ;;
  status) do_status ;;
  *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
