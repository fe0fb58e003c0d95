#!/usr/bin/env bash
# Stop the cluster scripts/slurm-up.sh started: cancel every job, wait until no job
# process is left, then stop the daemons by their PID files. Safe to rerun.
set -u
DIR=${SLURM_CI_DIR:-/var/tmp/hp-slurm}
export SLURM_CONF=$DIR/slurm.conf
ours() { local pid; [ -s "$1" ] || return 1; pid=$(cat "$1")
  [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$2" ] && echo "$pid"; }
stop() { local pid; pid=$(ours "$1" "$2") || return 0; kill -TERM "$pid" 2>/dev/null || true
  for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.1; done
  kill -KILL "$pid" 2>/dev/null || true; }
if ours "$DIR/run/slurmctld.pid" slurmctld >/dev/null; then
  scancel --partition=debug 2>/dev/null || true
  for _ in $(seq 150); do
    [ -z "$(squeue -h -o %A 2>/dev/null)" ] && [ "$(scontrol listpids 2>/dev/null | wc -l)" -le 1 ] && break
    sleep 0.1; done
fi
stop "$DIR/run/slurmd.pid" slurmd
stop "$DIR/run/slurmctld.pid" slurmctld
stop "$DIR/munge/munged.pid" munged
exit 0
