#!/usr/bin/env bash
# Builds the junction-gym wheel (the Python client with the `junction` server inside) into $1
# (default dist/) with maturin, reusing the workspace's target/release build.
#
#   scripts/wheel.sh [OUT_DIR]        (make wheel)
#
# maturin carries the server's shared libraries (libzmq, libsodium, …) into the wheel and points
# the binary at them with patchelf. It does so on target/maturin/junction, a hard link of cargo's
# target/release/deps/junction-<hash>, so the patch would also reach the workspace's own binary
# (which then no longer finds its libraries): keep a copy and write it back into both afterwards.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
out=${1:-dist}
venv=$(cd "${VENV:-.venv}" && pwd)
export PATH="$venv/bin:$PATH" # patchelf is a dev tool in the venv
cargo build --release -p junction --bin junction
keep=$(mktemp)
restore() {
  [[ -f target/maturin/junction ]] && cp "$keep" target/maturin/junction
  cp "$keep" target/release/junction
  rm -f "$keep"
}
trap restore EXIT
cp target/release/junction "$keep"
rm -rf target/maturin
"$venv/bin/maturin" build --release --out "$out"
