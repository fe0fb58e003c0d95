#!/usr/bin/env bash
# The whole test suite, from a fresh Debian machine with Rust (run as root or with the
# needed packages already present). Installs what it needs, then builds one profile
# (dev, with optimised dependencies) and runs every test.
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages: none needed yet beyond a C compiler for blake3's assembly. Later
# stages add theirs here (ffmpeg, libhdf5-dev, ...), installed only when missing.
need=()
command -v cc >/dev/null 2>&1 || need+=(gcc)
if [ ${#need[@]} -gt 0 ]; then
  apt-get update -q && apt-get install -y -q "${need[@]}"
fi
rustup component list --installed 2>/dev/null | grep -q '^rustfmt' || rustup component add rustfmt clippy || true

cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings
# The integration tests drive the real binaries, so build them first.
cargo build --workspace --bins --locked
cargo test --workspace --locked
