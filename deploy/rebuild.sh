#!/usr/bin/env bash
# One scheduled dataset rebuild: `pipeline run` over a kept build root (only new or
# changed captures are processed), with pipeline's exit codes mapped to what a scheduler
# alerts on. Called by the systemd service, the cron line and the CI job in deploy/.
#
#   deploy/rebuild.sh [-p PIPELINE] -m MANIFEST [STAGE…]
#
# Exit codes (what systemd's OnFailure=, cron's mail and CI see):
#   0  built, or nothing to do; quarantined episodes are listed on stderr (not a failure:
#      the rest of the rebuild went on), unless the manifest makes them fatal
#   0  the previous rebuild still holds the build root (pipeline's 3): skipped, logged
#   1  bad input: the manifest, or quarantines made fatal by `quarantine_fatal`
#   2  a stage failed or pipeline hit an internal error (see the run report)
set -uo pipefail
pipeline_bin="$(dirname "$0")/../target/release/pipeline"
manifest=""
while getopts "p:m:" o; do
  case "$o" in
    p) pipeline_bin="$OPTARG" ;;
    m) manifest="$OPTARG" ;;
    *) echo "usage: $0 [-p PIPELINE] -m MANIFEST [STAGE…]" >&2; exit 1 ;;
  esac
done
shift $((OPTIND - 1))
if [ -z "$manifest" ]; then
  echo "rebuild: -m MANIFEST is required" >&2
  exit 1
fi
if [ ! -x "$pipeline_bin" ]; then
  echo "rebuild: no pipeline binary at $pipeline_bin (cargo build --release, or -p)" >&2
  exit 2
fi
"$pipeline_bin" -m "$manifest" run --no-wait "$@"
code=$?
case "$code" in
  0)
    echo "rebuild: ok ($manifest)" >&2
    exit 0
    ;;
  3)
    echo "rebuild: skipped: the previous rebuild of $manifest still holds its build root" >&2
    exit 0
    ;;
  1)
    echo "rebuild: BAD INPUT in $manifest (the manifest, or quarantines it makes fatal): see the messages above and <build>/reports/last-run.json" >&2
    exit 1
    ;;
  *)
    echo "rebuild: FAILED ($manifest, exit $code): a stage failed or pipeline hit an internal error; see <build>/reports/last-run.json and <build>/logs/" >&2
    exit 2
    ;;
esac
