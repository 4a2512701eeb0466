# Two commands set everything up on a fresh machine:
#   make quickstart   -- create .venv, install, run the main job on the built-in default
#   make test         -- create/use .venv, run the test suite (its caches go to a temp folder)
#   make clean        -- remove the venvs, the quickstart's folder and the caches it reads
#                        (runs/cache, runs/spatial/cache), so the next `make quickstart` starts
#                        fresh; your own runs elsewhere under runs/ (sft, rl, spatial/<name>,
#                        experiments) are kept.
# On CI (CI=true) `make test` also installs the LIBERO backend into .venv-libero and the pi0.5
# backend into .venv-pi05 and runs their tests there; elsewhere run `make test-libero` (a ~3 GB
# venv) and `make test-pi05` for those.
# The pi0.5 backbone (LeRobot, Python 3.12) lives in .venv-pi05: `make test-pi05` builds it
# (about 6 GB: PyPI's torch 2.11 for Python 3.12 is the CUDA build) and runs its tests there.
# `make gpu-check` runs the GPU smoke check (it says so and exits 0 on a machine without a GPU).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev
LIBERO_VENV := .venv-libero
LIBERO_STAMP := $(LIBERO_VENV)/.installed
PI05_VENV := .venv-pi05
PI05_STAMP := $(PI05_VENV)/.installed

export MUJOCO_GL ?= egl

# Bytecode for every installed package, compiled on every core (see the dev install below).
COMPILE = $(BIN)/python -m compileall -q -j 0 "$$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_path("purelib"))')" > /dev/null 2>&1 || true
# Bytecode for what the main job imports, written by importing it once (see the install below).
WARM = env -u PYTHONDONTWRITEBYTECODE $(BIN)/python scripts/warm_bytecode.py || echo "warning: scripts/warm_bytecode.py failed; the install goes on (only startup is slower)"

.PHONY: quickstart test test-main test-libero test-pi05 install libero pi05 gpu-check clean bench

# The install: one pip call with the CPU build of PyTorch pinned, so the range in pyproject.toml pulls
# nothing bigger. Bytecode is written here on purpose: where PYTHONDONTWRITEBYTECODE is set (as on our
# VMs) Python never writes it later, and every process would compile torch from source. The main job
# needs only what its processes import, so scripts/warm_bytecode.py imports that once (a third of the
# time of compiling every file; docs/results/performance.md); a failed warm-up costs speed, not
# correctness, so it only warns. (Comments sit outside the recipes, which make would echo.)
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q --no-compile torch==2.13.0 -e .
	$(WARM)
	@touch $(STAMP)

# The test tools and Ray (its engine's tests) on top, for `make test` only: the quickstart needs neither.
# The test suite starts hundreds of processes that import far more than the main job, so everything is
# compiled, on every core (compileall; pip compiles one file at a time). COMPILE ignores its exit
# status: a few files written for newer Pythons (torch's own tests) never compile, which pip ignores too.
$(DEV_STAMP): $(STAMP)
	$(BIN)/pip install -q --no-compile -e '.[dev]'
	$(COMPILE)
	@touch $(DEV_STAMP)

$(LIBERO_STAMP): pyproject.toml scripts/install_libero.sh
	bash scripts/install_libero.sh $(LIBERO_VENV)
	@touch $(LIBERO_STAMP)

$(PI05_STAMP): pyproject.toml scripts/install_pi05.sh
	bash scripts/install_pi05.sh $(PI05_VENV)
	@touch $(PI05_STAMP)

install: $(STAMP)

libero: $(LIBERO_STAMP)

pi05: $(PI05_STAMP)

quickstart: $(STAMP)
	$(BIN)/savla quickstart

# The suite runs in TEST_WORKERS pytest processes (pytest-xdist; `auto` = one per core, at most 4), a test
# file per process at a time, so a module's fixtures (the Ray scenario, the quickstart smoke run) are built
# once. On a quiet 2-core VM: 394 s on two workers against 642 s in one process (docs/results/performance.md).
# TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= auto
test-main: $(DEV_STAMP)
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q --durations=15 -n $(TEST_WORKERS) --maxprocesses 4 --dist loadfile

test-libero: $(LIBERO_STAMP)
	SAVLA_REQUIRE_LIBERO=1 OMP_NUM_THREADS=1 LP_NUM_THREADS=1 $(LIBERO_VENV)/bin/python -m pytest -q tests/envs/libero

test-pi05: $(PI05_STAMP)
	SAVLA_REQUIRE_PI05=1 OMP_NUM_THREADS=1 $(PI05_VENV)/bin/python -m pytest -q tests/models/pi05 tests/models/test_pi05_config.py

gpu-check:
	bash scripts/gpu_check.sh

ifeq ($(CI),true)
test: test-main test-libero test-pi05
else
test: test-main
endif

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_envs.py

clean:
	rm -rf $(VENV) $(LIBERO_VENV) $(PI05_VENV) runs/quickstart runs/cache runs/spatial/cache
