#!/usr/bin/env bash
# Cargo's `rustc-workspace-wrapper` (.cargo/config.toml): called as `rustc-lint.sh RUSTC
# ARGS…` for every unit of a workspace member (its dependencies never come here).
#
# Without HP_LINT=1 it only runs RUSTC ARGS…: a plain build, whatever toolchain the user has.
# With HP_LINT=1 (scripts/test.sh on a cold target/) it first lints the unit with clippy
# (`clippy-driver`, the same arguments, type-checked only, its output in a scratch folder)
# at `-D warnings`, then compiles it. The lints then ride along with the build: `cargo
# clippy` would first check every dependency again in its own check-mode units, which
# share nothing with the build (about 6 minutes of a cold run on 2 cores), while the
# clippy pass here reads the dependencies' metadata the build has already made. The
# targets are the build's (`--workspace --bins --tests`: the libraries, binaries, unit and
# integration tests, build scripts), which is `--all-targets` for a workspace without
# benches or examples (a tidy test checks both, and that a lint fails the build).
set -euo pipefail
rustc=$1
shift
lint=0
[ "${HP_LINT:-}" = 1 ] && lint=1
# Cargo's queries (`-vV`, `--print …`) compile nothing.
for a in "$@"; do
  case $a in -vV | -V | --version | --print | --print=*) lint=0 ;; esac
done
if [ "$lint" = 1 ]; then
  orig=("$@")
  scratch=$(mktemp -d)
  trap 'rm -rf "$scratch"' EXIT
  args=()
  while [ $# -gt 0 ]; do
    case $1 in
      # Only the metadata, and into the scratch folder: the build's own files are rustc's.
      --emit=*) args+=(--emit=metadata) ;;
      --out-dir) args+=(--out-dir "$scratch"); shift ;;
      --out-dir=*) args+=("--out-dir=$scratch") ;;
      # No incremental state shared with the compile below.
      -C)
        case ${2:-} in
          incremental=*) shift ;;
          *) args+=("$1" "${2:-}"); shift ;;
        esac
        ;;
      -Cincremental=*) ;;
      # Diagnostics only: an `artifacts` notice would tell cargo the unit's metadata is
      # ready (it starts dependents on it) before rustc has written it.
      --json=*) args+=(--json=diagnostic-rendered-ansi) ;;
      *) args+=("$1") ;;
    esac
    shift
  done
  clippy-driver "$rustc" "${args[@]}" -D warnings
  rm -rf "$scratch"
  trap - EXIT
  # The compile below gets the original arguments, untouched.
  set -- "${orig[@]}"
fi
exec "$rustc" "$@"
