#!/usr/bin/env bash
# Makes PyTorch 2.13.0 importable in a venv (for the Stable-Baselines3 adapter and its tests)
# without installing it there: the wheels are unpacked once under ~/.cache/junction/torch-py and
# the venv gets a .pth file naming that folder. Usage: scripts/torch-py.sh VENV_PYTHON
#
# The package index has no CPU-only PyTorch for Linux x86_64: its torch wheel is built with CUDA
# and `import torch` loads libtorch_cuda.so, which links cuDNN, cuBLAS, cuFFT, cuRAND, cuSPARSE,
# cuSPARSELt, cuFile, NCCL, NVSHMEM and NVRTC. This is the smallest set that imports: those
# libraries' wheels (2.2 GB with torch, 5.1 GB unpacked) and none of what torch also asks for
# (triton, cuSOLVER, NVTX, cuda-bindings, the cuda-toolkit meta package). The pure-Python
# dependencies (sympy, networkx, jinja2, fsspec, filelock, typing-extensions) are installed into
# the venv by pip as usual. Linux x86_64 with CPython 3.11 only (the cached torch wheel's tags);
# elsewhere it says so and exits 0, and the tests that need torch are skipped.
#
# Idempotent: a complete unpack is detected by a stamp file and only the .pth is (re)written.
# scripts/libtorch.sh fetches three of these wheels already (same folder, same pins).
set -euo pipefail

VPY="${1:?usage: scripts/torch-py.sh VENV_PYTHON}"
TORCH_VERSION=2.13.0
CACHE="${JUNCTION_CACHE:-$HOME/.cache/junction}"
WHEELS="$CACHE/wheels"
DEST="$CACHE/torch-py-$TORCH_VERSION"
STAMP="$DEST/.stamp"
# The libraries torch links, pinned as torch 2.13.0 pins them (cuda-toolkit 13.0.3's extras).
LIBS=(
  nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85 nvidia-cudnn-cu13==9.20.0.48
  nvidia-cusparselt-cu13==0.8.1 nvidia-nccl-cu13==2.29.7 nvidia-nvshmem-cu13==3.4.5
  nvidia-cublas==13.1.1.3 nvidia-cuda-nvrtc==13.0.88 nvidia-cufft==12.0.0.61
  nvidia-cufile==1.15.1.6 nvidia-curand==10.4.0.35 nvidia-cusparse==12.6.3.3
  nvidia-nvjitlink==13.5.79
)

tag=$("$VPY" -c 'import sys, platform; print(f"cp{sys.version_info[0]}{sys.version_info[1]}-{sys.platform}-{platform.machine()}")')
if [[ "$tag" != "cp311-linux-x86_64" ]]; then
  echo "torch-py: $tag is not cp311-linux-x86_64: PyTorch not set up (the Stable-Baselines3 tests are skipped)" >&2
  exit 0
fi

if [[ ! -f "$STAMP" ]]; then
  mkdir -p "$WHEELS"
  wheel_of() { # requirement -> its cached wheel, if any
    local name="${1%%==*}" version="${1##*==}"
    compgen -G "$WHEELS/${name//-/_}-$version-*.whl" | head -n1 || true
  }
  missing=()
  for req in "torch==$TORCH_VERSION" "${LIBS[@]}"; do
    [[ -n "$(wheel_of "$req")" ]] || missing+=("$req")
  done
  if ((${#missing[@]})); then
    echo "torch-py: fetching ${#missing[@]} wheels into $WHEELS (once; up to 2.2 GB)" >&2
    "$VPY" -m pip download --quiet --progress-bar off --no-deps --dest "$WHEELS" \
      --only-binary=:all: --python-version 3.11 --implementation cp \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
      --platform manylinux_2_25_x86_64 --platform manylinux_2_18_x86_64 \
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
      --platform manylinux_2_12_x86_64 --platform manylinux2010_x86_64 \
      --platform manylinux_2_5_x86_64 --platform manylinux1_x86_64 "${missing[@]}" >&2
  fi
  wheels=()
  for req in "torch==$TORCH_VERSION" "${LIBS[@]}"; do wheels+=("$(wheel_of "$req")"); done
  echo "torch-py: unpacking into $DEST (once)" >&2
  TMP="$DEST.tmp.$$"
  rm -rf "$TMP"
  trap 'rm -rf "$TMP"' EXIT
  "$VPY" -m pip install --quiet --progress-bar off --no-deps --no-compile --target "$TMP" "${wheels[@]}" >&2
  touch "$TMP/.stamp"
  rm -rf "$DEST"
  mv "$TMP" "$DEST"
  trap - EXIT
fi

site=$("$VPY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$DEST" > "$site/junction-torch.pth"

# Stable-Baselines3 and sb3-contrib without their dependency on torch's CUDA extras (pip would
# try to add triton and the rest to a torch it sees installed), then what they and torch import.
# (find_spec only: importing torch takes seconds.)
present='import importlib.util as u, sys; sys.exit(not all(u.find_spec(m) for m in ("torch", "stable_baselines3", "sb3_contrib", "cloudpickle", "sympy")))'
if ! "$VPY" -c "$present" >/dev/null 2>&1; then
  echo "torch-py: installing stable-baselines3, sb3-contrib and torch's pure-Python dependencies" >&2
  "$VPY" -m pip install --quiet --progress-bar off "typing-extensions>=4.10" filelock \
    "sympy>=1.13.3" "networkx>=2.5.1" jinja2 "fsspec>=0.8.5" cloudpickle 2>&1 \
    | grep -v "^torch \|dependency resolver" >&2 || true
  "$VPY" -m pip install --quiet --progress-bar off --no-deps "stable-baselines3==2.9.2" \
    "sb3-contrib==2.9.2" >&2
  "$VPY" -c 'import torch, stable_baselines3, sb3_contrib'
fi
