#!/usr/bin/env bash
# A single-node Slurm cluster (munged + slurmctld + slurmd) on loopback, for the Slurm
# executor's tests: Debian 12's Slurm 22.05, run as root, no systemd, every file under one
# folder ($SLURM_CI_DIR, default /var/tmp/hp-slurm). The recipe and its measured pitfalls:
# ../shared/reference/slurm.md. Idempotent: a healthy cluster from an earlier call is left
# as it is. Prints `export SLURM_CONF=…`, so:  eval "$(bash scripts/slurm-up.sh)"
# Stop it with scripts/slurm-down.sh.
set -euo pipefail
DIR=${SLURM_CI_DIR:-/var/tmp/hp-slurm}
CPUS=${SLURM_CI_CPUS:-}
say() { echo "slurm-up: $*" >&2; }
# The PID in FILE when that process is alive and named NAME (a reused PID is not ours).
ours() { local pid; [ -s "$1" ] || return 1; pid=$(cat "$1")
  [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$2" ] && echo "$pid"; }
stop() { local pid; pid=$(ours "$1" "$2") || return 0; kill -TERM "$pid" 2>/dev/null || true
  for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.1; done
  kill -KILL "$pid" 2>/dev/null || true; }

# Packages: 8 of them, about 9 s (the stock services stay off while no system-wide
# slurm.conf exists).
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null ||
   ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurmctld slurmd slurm-client munge"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    slurmctld slurmd slurm-client munge >/dev/null
fi
export SLURM_CONF=$DIR/slurm.conf
if ours "$DIR/munge/munged.pid" munged >/dev/null && ours "$DIR/run/slurmctld.pid" slurmctld >/dev/null &&
   ours "$DIR/run/slurmd.pid" slurmd >/dev/null &&
   sinfo -h -n localhost -o %T 2>/dev/null | grep -Eqx 'idle|mixed|allocated|completing'; then
  say "already up"; echo "export SLURM_CONF=$SLURM_CONF"; exit 0
fi
stop "$DIR/run/slurmd.pid" slurmd; stop "$DIR/run/slurmctld.pid" slurmctld
stop "$DIR/munge/munged.pid" munged
rm -rf "$DIR/state" "$DIR/spool" "$DIR/run" "$DIR/log" "$DIR/munge"
mkdir -p "$DIR/state" "$DIR/spool" "$DIR/run" "$DIR/log"
install -d -m 0755 "$DIR/munge"   # munged refuses a socket folder others cannot traverse
mungekey -c -f -b 1024 -k "$DIR/munge/munge.key"; chmod 0600 "$DIR/munge/munge.key"
munged --socket="$DIR/munge/munge.socket.2" --key-file="$DIR/munge/munge.key" \
  --pid-file="$DIR/munge/munged.pid" --log-file="$DIR/munge/munged.log" \
  --seed-file="$DIR/munge/munged.seed"

HW=$(env -u SLURM_CONF slurmd -C | head -1 | sed 's/^NodeName=[^ ]* //')
EXTRA=
if [ -n "$CPUS" ]; then
  HW="CPUs=$CPUS $(echo "$HW" | grep -o 'RealMemory=[0-9]*')"; EXTRA=SlurmdParameters=config_overrides
fi
cat >"$SLURM_CONF" <<CONF
ClusterName=hp
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
SlurmctldPort=${SLURM_CI_CTLD_PORT:-6817}
SlurmdPort=${SLURM_CI_SLURMD_PORT:-6818}
CommunicationParameters=NoCtldInAddrAny,NoInAddrAny
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$DIR/munge/munge.socket.2
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/run/slurmctld.pid
SlurmdPidFile=$DIR/run/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
SchedulerParameters=batch_sched_delay=0
DependencyParameters=kill_invalid_depend
MinJobAge=3600
KillWait=5
$EXTRA
NodeName=localhost $HW State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
slurmctld
slurmd
for _ in $(seq 300); do [ "$(sinfo -h -n localhost -o %T 2>/dev/null)" = idle ] && break; sleep 0.1; done
[ "$(sinfo -h -n localhost -o %T 2>/dev/null)" = idle ] ||
  { say "the node did not become idle"; tail -n 20 "$DIR/log/slurmctld.log" "$DIR/log/slurmd.log" >&2; exit 1; }
jid=$(sbatch --parsable -o /dev/null -J hp-smoke --wrap true)
st=
for _ in $(seq 300); do
  st=$(squeue -h -t all -j "$jid" -o %T 2>/dev/null || true)
  case $st in COMPLETED|FAILED|CANCELLED|TIMEOUT|NODE_FAIL) break ;; esac; sleep 0.1; done
[ "$st" = COMPLETED ] || { say "smoke job $jid ended '$st'"; exit 1; }
say "up (SLURM_CONF=$SLURM_CONF)"
echo "export SLURM_CONF=$SLURM_CONF"
