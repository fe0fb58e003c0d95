#!/usr/bin/env bash
# Install the scheduled rebuild: the systemd service + timer (+ the alert unit), or a
# cron line for machines without systemd. Fills in the project root, the manifest, the
# pipeline binary and the user, writes the files, and prints what to run next.
#
#   deploy/install.sh -m MANIFEST [-r ROOT] [-p PIPELINE] [-u USER] [-d DEST] [--cron]
#
# ROOT: the project (default: this checkout); MANIFEST relative to it; PIPELINE: the
# binary (default ROOT/target/release/pipeline); DEST: where units go (default
# /etc/systemd/system; with --cron, /etc/cron.d).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/.." && pwd)"
manifest=""
pipeline_bin=""
user="$(id -un)"
dest=""
cron=0
while [ $# -gt 0 ]; do
  case "$1" in
    -m) manifest="$2"; shift 2 ;;
    -r) root="$(cd "$2" && pwd)"; shift 2 ;;
    -p) pipeline_bin="$2"; shift 2 ;;
    -u) user="$2"; shift 2 ;;
    -d) dest="$2"; shift 2 ;;
    --cron) cron=1; shift ;;
    *) echo "usage: $0 -m MANIFEST [-r ROOT] [-p PIPELINE] [-u USER] [-d DEST] [--cron]" >&2; exit 1 ;;
  esac
done
[ -n "$manifest" ] || { echo "install: -m MANIFEST is required" >&2; exit 1; }
[ -f "$root/$manifest" ] || { echo "install: no manifest $root/$manifest" >&2; exit 1; }
pipeline_bin="${pipeline_bin:-$root/target/release/pipeline}"
case "$pipeline_bin" in /*) ;; *) pipeline_bin="$(pwd)/$pipeline_bin" ;; esac
[ -x "$pipeline_bin" ] || { echo "install: no pipeline binary at $pipeline_bin (cargo build --release)" >&2; exit 1; }
fill() {
  sed -e "s|@ROOT@|$root|g" -e "s|@MANIFEST@|$manifest|g" \
      -e "s|@PIPELINE@|$pipeline_bin|g" -e "s|@USER@|$user|g" "$1"
}
if [ "$cron" = 1 ]; then
  dest="${dest:-/etc/cron.d}"
  mkdir -p "$dest"
  fill "$here/cron/hp-rebuild.cron.in" > "$dest/hp-rebuild"
  echo "install: wrote $dest/hp-rebuild (cron picks it up by itself)"
  exit 0
fi
dest="${dest:-/etc/systemd/system}"
mkdir -p "$dest"
fill "$here/systemd/hp-rebuild.service.in" > "$dest/hp-rebuild.service"
cp "$here/systemd/hp-rebuild.timer" "$dest/hp-rebuild.timer"
cp "$here/systemd/hp-rebuild-alert@.service" "$dest/hp-rebuild-alert@.service"
echo "install: wrote hp-rebuild.service, hp-rebuild.timer and hp-rebuild-alert@.service to $dest"
echo "next: systemctl daemon-reload && systemctl enable --now hp-rebuild.timer"
echo "      (systemctl start hp-rebuild.service rebuilds now; journalctl -u hp-rebuild follows it)"
