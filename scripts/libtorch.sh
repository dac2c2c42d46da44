#!/usr/bin/env bash
# Installs the libtorch that tch 0.26 links against (PyTorch 2.13.0, CPU use) under
# ~/.cache/junction/libtorch and prints its LIBTORCH directory on stdout (the last line).
# Linux x86_64 only (the wheels' platform); needs python3 with pip and the network to PyPI once.
#
# tch's own download feature cannot reach its host here, so the libraries come from PyPI's wheels:
# from torch only the headers and the four shared libraries tch needs; from two NVIDIA wheels the
# CUDA runtime and CUPTI libraries that libtorch_cpu.so links against (its RPATH looks in
# torch/lib/../../nvidia/cu13/lib, so they are laid out side by side). Idempotent: a complete
# install is detected by a stamp file and left alone.
#
#   LIBTORCH=$(scripts/libtorch.sh | tail -n1)
set -euo pipefail

TORCH_VERSION=2.13.0
CUDART_VERSION=13.0.96
CUPTI_VERSION=13.0.85
CACHE="${JUNCTION_CACHE:-$HOME/.cache/junction}"
WHEELS="$CACHE/wheels"
DEST="$CACHE/libtorch"
STAMP="$DEST/.stamp-$TORCH_VERSION"
PYTHON="${PYTHON:-python3}"

if [[ -f "$STAMP" && -f "$DEST/torch/lib/libtorch_cpu.so" ]]; then
  echo "$DEST/torch"
  exit 0
fi

mkdir -p "$WHEELS"
have() { compgen -G "$WHEELS/$1" >/dev/null; }
if ! have "torch-$TORCH_VERSION-cp311-*.whl" || ! have "nvidia_cuda_runtime-$CUDART_VERSION-*.whl" \
   || ! have "nvidia_cuda_cupti-$CUPTI_VERSION-*.whl"; then
  echo "libtorch: fetching the PyTorch $TORCH_VERSION wheels into $WHEELS (once; about 540 MB)" >&2
  # Pinned tags, so the same files come whatever Python runs pip (only the shared libraries are used).
  "$PYTHON" -m pip download --quiet --progress-bar off --no-deps --dest "$WHEELS" \
    --only-binary=:all: --python-version 3.11 --platform manylinux_2_28_x86_64 \
    --platform manylinux_2_25_x86_64 --platform manylinux_2_17_x86_64 \
    "torch==$TORCH_VERSION" "nvidia-cuda-runtime==$CUDART_VERSION" "nvidia-cuda-cupti==$CUPTI_VERSION" >&2
fi

first() { compgen -G "$WHEELS/$1" | head -n1; }
TORCH_WHL=$(first "torch-$TORCH_VERSION-cp311-*.whl")
CUDART_WHL=$(first "nvidia_cuda_runtime-$CUDART_VERSION-*.whl")
CUPTI_WHL=$(first "nvidia_cuda_cupti-$CUPTI_VERSION-*.whl")

# Unpack into a fresh directory, then move it into place, so an interrupted run leaves nothing half-made.
TMP="$CACHE/libtorch.tmp.$$"
rm -rf "$TMP"
mkdir -p "$TMP"
trap 'rm -rf "$TMP"' EXIT
unzip_py() { # wheel, patterns… (unzip may be missing; Python's zipfile is always there)
  "$PYTHON" - "$TMP" "$@" <<'PY'
import fnmatch, sys, zipfile
dest, wheel, *patterns = sys.argv[1:]
with zipfile.ZipFile(wheel) as z:
    names = [n for n in z.namelist() if any(fnmatch.fnmatch(n, p) for p in patterns)]
    if not names:
        sys.exit(f"libtorch: nothing matched {patterns} in {wheel}")
    z.extractall(dest, names)
PY
}
echo "libtorch: unpacking into $DEST" >&2
unzip_py "$TORCH_WHL" 'torch/include/*' 'torch/lib/libtorch_cpu.so' 'torch/lib/libtorch.so' \
  'torch/lib/libc10.so' 'torch/lib/libgomp.so.1'
unzip_py "$CUDART_WHL" 'nvidia/cu13/lib/libcudart.so.13'
unzip_py "$CUPTI_WHL" 'nvidia/cu13/lib/libcupti.so.13'
touch "$TMP/.stamp-$TORCH_VERSION"
rm -rf "$DEST"
mv "$TMP" "$DEST"
trap - EXIT
echo "$DEST/torch"
