# junction — set-up, the reference experiment, and the test suite.
#
#   make setup   venv + Python client (editable, with dev tools) + libtorch + release build of the workspace
#                + PyTorch and Stable-Baselines3 in the venv (for the SB3 adapter's tests; cached)
#   make main    set-up, then the reference experiment (a small sweep through the server)
#   make test    set-up, then the whole test suite (what CI runs: .ci/run)
#   make bench   set-up, then the benchmark suite: rewrites docs/benchmarks.md (BENCH_ARGS=--quick: smoke run)
#   make wheel   dist/junction_gym-<version>-<tags>.whl: the Python client with the server inside
#   make sdist   dist/junction_gym-<version>.tar.gz: the same from source (needs a Rust toolchain)

SHELL := bash
.SHELLFLAGS := -euo pipefail -c
.DEFAULT_GOAL := help
.DELETE_ON_ERROR:
MAKEFLAGS += --no-builtin-rules

PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.stamp
PYPROJECT := clients/python/pyproject.toml
# pip >= 21.3 installs pyproject-only packages in editable mode (PEP 660).
PIP_MIN_MAJOR := 22

JUNCTION := target/release/junction

# libtorch for the baselines crate (tch 0.26 = PyTorch 2.13.0), installed by scripts/libtorch.sh.
# Only junction-baselines links it; `cargo build -p junction` needs none of this.
export LIBTORCH := $(HOME)/.cache/junction/libtorch/torch

# The reference experiment run by `make main`: the paper's experiment at its size at density 0.1
# (the paper's): Net B and Net M for z = -1, -5, -10, each over 3 training seeds, 20,000 training
# trials per net with the reference baselines/dqn.toml, 1000 evaluation trials per policy, beside
# random and go-when-safe over margins 0-64 m; every episode played through a `junction serve`
# that the sweep starts and stops. The 12 nets learn as two populations of 6, one per core
# (docs/sweeps.md). About 10 minutes on 2 cores. A rerun resumes (finished cells are skipped).
# The three densities and 10 seeds: docs/results.md.
MAIN_OUT ?= out/main
MAIN_CMD ?= target/release/junction-baselines sweep --serve --densities 0.1 --z -1,-5,-10 \
	--episodes 20000 --eval-episodes 1000 --seeds 1,2,3 --population 6 --out $(MAIN_OUT)

.PHONY: help setup venv ray rust-tools system-libs libtorch torch build main test bench wheel sdist

help:
	@echo "make main    # set-up on a fresh machine, then the reference experiment"
	@echo "make test    # set-up, then the whole test suite (what CI runs)"
	@echo "make setup   # only the set-up (venv, Python client, release build)"
	@echo "make bench   # benchmark suite, rewrites docs/benchmarks.md (BENCH_ARGS=--quick for a smoke run)"
	@echo "make wheel   # dist/junction_gym-*.whl with the junction server inside (pip install it anywhere)"

setup: venv rust-tools system-libs libtorch torch build ray

# libzmq built with libsodium (CURVE), which the server and the Rust client link (.cargo/config.toml
# replaces zmq-sys's vendored build, which has no CURVE). Installed with apt-get when missing and
# root (as CI runs); otherwise says what to install.
system-libs:
	@if pkg-config --exists libzmq libsodium >/dev/null 2>&1; then \
	  echo "setup: libzmq $$(pkg-config --modversion libzmq) and libsodium are installed"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  echo "setup: installing libzmq3-dev libsodium-dev pkg-config with apt-get"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	    libzmq3-dev libsodium-dev pkg-config >/dev/null; \
	else \
	  echo "setup: libzmq with libsodium is missing. Install it (Debian/Ubuntu:" \
	       "sudo apt-get install libzmq3-dev libsodium-dev pkg-config; Fedora:" \
	       "sudo dnf install zeromq-devel libsodium-devel pkgconf), then rerun make setup" >&2; \
	  exit 1; \
	fi

# Create the venv when it is missing or broken; (re)install the Python client when the stamp is
# missing or older than its pyproject.toml.
venv:
	@if ! $(VPY) -c 'import sys' >/dev/null 2>&1; then \
	  echo "setup: creating $(VENV) with $$(command -v $(PYTHON))"; \
	  rm -rf $(VENV); \
	  if ! $(PYTHON) -m venv $(VENV); then \
	    echo "setup: '$(PYTHON) -m venv' failed; install Python >= 3.10 with the venv module" \
	         "(on Debian: apt-get install python3-venv)" >&2; \
	    exit 1; \
	  fi; \
	fi
	@if [ -f $(STAMP) ] && [ ! $(PYPROJECT) -nt $(STAMP) ]; then \
	  echo "setup: Python client is current ($(STAMP))"; \
	else \
	  if ! $(VPY) -c 'import sys, pip; sys.exit(int(pip.__version__.split(".")[0]) < $(PIP_MIN_MAJOR))' \
	       >/dev/null 2>&1; then \
	    echo "setup: upgrading pip"; \
	    $(VPY) -m pip install --progress-bar off --upgrade pip; \
	  fi; \
	  echo "setup: installing clients/python[dev] (editable)"; \
	  $(VPY) -m pip install --progress-bar off -e 'clients/python[dev]'; \
	  touch $(STAMP); \
	fi

# Ray, the optional extra scripts/sweep_ray.py runs on, for its test (tests/test_sweep_ray.py);
# installed once (pip's cache keeps the wheel), then only checked.
ray: venv
	@$(VPY) -c 'import ray' >/dev/null 2>&1 || $(VPY) -m pip install --progress-bar off -e 'clients/python[ray]'

# clippy and rustfmt are needed by `make test`.
rust-tools:
	@if ! cargo clippy --version >/dev/null 2>&1 || ! cargo fmt --version >/dev/null 2>&1; then \
	  echo "setup: adding rustup components clippy and rustfmt"; \
	  rustup component add clippy rustfmt; \
	fi

# Idempotent: fetches the wheels and unpacks them once (~/.cache/junction), then only checks.
libtorch:
	@scripts/libtorch.sh >/dev/null

# PyTorch (CUDA build: the package index has no CPU-only one for Linux; its libraries are
# unpacked once under ~/.cache/junction/torch-py-*, the venv gets a .pth naming them) and
# stable-baselines3 + sb3-contrib. Idempotent; skipped (with a note) off CPython 3.11 x86_64.
torch: venv
	@scripts/torch-py.sh $(VPY)

build: libtorch
	cargo build --release --workspace --bins

main: setup
	$(MAIN_CMD)

test: setup
	cargo fmt --all -- --check
	# Every build below resolves the features setup's build did, so none compiles the tree again.
	$(PYTHON) scripts/check_features.py
	cargo clippy --workspace --all-targets --release -- -D warnings
	cargo test --workspace --release
	# Each criterion benchmark once, in test mode (built with the release artifacts above, where
	# `cargo bench --no-run` would rebuild the workspace in the bench profile); `--bench` names
	# the one bench target, as `--benches` would also rerun every library's unit tests.
	cargo test --release -p junction --bench hot_paths
	$(VENV)/bin/ruff check clients/python tests bench scripts
	$(VENV)/bin/ruff format --check clients/python tests bench scripts
	# Two workers (pytest-xdist): most tests wait on a server's replies; each file stays on one
	# worker (--dist loadfile), as its module-scoped servers and fixtures expect.
	$(VENV)/bin/pytest -q -n 2 --dist loadfile tests clients/python/tests

# The wheel (root pyproject.toml, maturin `bindings = "bin"`): the Python client and the release
# `junction`, built in the workspace's target/ (after `make build` nothing is compiled again).
# Tagged manylinux for this machine's glibc (maturin checks the binary's symbol versions).
wheel: venv
	scripts/wheel.sh dist

sdist: venv
	$(VENV)/bin/maturin sdist --out dist

# The whole suite (bench/suite.py): in-process, ZeroMQ, peers (installed into .venv-peers), memory,
# DQN training and a callgrind profile; raw results in bench/results/latest.json.
BENCH_ARGS ?=
bench: setup
	$(VPY) bench/suite.py $(BENCH_ARGS)
