#!/usr/bin/env bash
# Builds the junction-gym wheel (the Python client with the `junction` server inside) into $1
# (default dist/) with maturin, reusing the workspace's target/release build.
#
#   scripts/wheel.sh [OUT_DIR]        (make wheel)
#
# maturin carries the server's shared libraries (libzmq, libsodium, …) into the wheel and points
# the binary at them with patchelf. It does so on target/maturin/junction, a hard link of cargo's
# target/release/deps/junction-<hash> (itself hard-linked as target/release/junction), so the
# patch would also reach the workspace's own binary (which then no longer finds its libraries):
# keep a copy and put it back at every one of those names afterwards. Each is replaced
# atomically (a copy written beside it, then renamed over it), never written in place: a
# `junction serve` running from target/release/junction (a test, a notebook) keeps its file,
# where writing into it fails with "Text file busy" (and deps/ gets its own file before maturin
# runs, so that the patch does not write into the running one either).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
out=${1:-dist}
venv=$(cd "${VENV:-.venv}" && pwd)
export PATH="$venv/bin:$PATH" # patchelf is a dev tool in the venv
cargo build --release -p junction --bin junction
keep=$(mktemp)
# The names of the binary cargo wrote: target/release/junction and its hard links in deps/.
mapfile -t names < <(find target/release/deps -maxdepth 1 -samefile target/release/junction)
names+=(target/release/junction)
put_back() { # put_back PATH: $keep at PATH, by rename (mode and mtime kept)
  cp -p "$keep" "$1.wheel-tmp.$$"
  mv -f "$1.wheel-tmp.$$" "$1"
}
restore() {
  local status=$?
  [[ -f target/maturin/junction ]] && put_back target/maturin/junction
  for name in "${names[@]}"; do
    put_back "$name"
  done
  rm -f "$keep"
  exit "$status"
}
trap restore EXIT
cp -p target/release/junction "$keep"
# Give deps/ a file of its own before maturin links and patches it, so that the patch never
# writes into the file a running server executes.
for name in "${names[@]}"; do
  [[ $name == target/release/junction ]] || put_back "$name"
done
rm -rf target/maturin
"$venv/bin/maturin" build --release --out "$out"
