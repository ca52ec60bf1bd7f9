# vlafail-rl: `make demo` runs the main job, `make test` runs the tests. Both set up first.
# `make setup` is idempotent: re-running it only re-installs what changed.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
# torch 2.13.0 is the CPU build that lies on the development machines' disk; any other spec
# makes pip download a multi-GB CUDA build there. Override on GPU machines, e.g.
# `make setup TORCH_SPEC='torch==2.13.0 --index-url ...'`.
TORCH_SPEC ?= torch==2.13.0
STAMP  := $(VENV)/.vlafail-installed
# The LeRobot environment (.venv-lerobot): Python 3.12, lerobot 0.7.1 (pi0, pi05, SmolVLA) and
# the package's serving part, without the simulator. lerobot needs numpy >= 2 and Python >= 3.12,
# ManiSkill's motion planner numpy < 2, so the two cannot share one environment; a LeRobot
# policy reaches collection through `vlafail serve`. About 6 GB (torch's CUDA build: the CPU
# wheel on disk is for Python 3.11 only). Skip it with `make setup LEROBOT=0`.
LEROBOT       ?= 1
LEROBOT_SPEC  ?= lerobot[pi,smolvla,dataset,training]==0.7.1
LR_VENV       := .venv-lerobot
LR_STAMP      := $(LR_VENV)/.vlafail-installed

.PHONY: setup system-deps test test-fast demo lint format bench clean help

help:
	@echo "make demo   - set up and run the main job (prints the metrics table and report path)"
	@echo "make test   - set up and run the test suite"
	@echo "make setup  - create .venv and install everything (idempotent)"
	@echo "make lint   - ruff check and format check"
	@echo "make bench  - run the benchmarks in benchmarks/"

setup: system-deps $(STAMP) $(if $(filter 1,$(LEROBOT)),$(LR_STAMP))

# System packages ManiSkill needs for CPU rendering (a Mesa Vulkan driver); detects what the
# machine has and exits at once when nothing is missing.
system-deps:
	@bash tools/install_system_deps.sh

$(STAMP): pyproject.toml Makefile
	@$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if (3, 10) <= v < (3, 13) else "vlafail-rl needs Python 3.10-3.12 (mplib has no wheels past 3.12); got %d.%d: set PYTHON=python3.x" % v)'
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH_SPEC)
	$(PIP) install -q -e ".[dev]"
	@touch $@

$(LR_STAMP): pyproject.toml Makefile
	@test -x $(LR_VENV)/bin/python || "$$(bash tools/find_python312.sh)" -m venv $(LR_VENV)
	$(LR_VENV)/bin/python -m pip install -q --upgrade pip
	$(LR_VENV)/bin/python -m pip install -q "$(LEROBOT_SPEC)" "tensordict>=0.13" "tyro>=0.8" \
		"websockets>=13" "msgpack>=1.0" "pytest>=8"
	$(LR_VENV)/bin/python -m pip install -q --no-deps -e .
	@touch $@

# The suite runs on TEST_WORKERS processes (pytest-xdist; each test file stays in one worker, so
# its module fixtures are built once), each torch on one thread unless OMP_NUM_THREADS says
# otherwise: two 2-thread torch processes on 2 cores slow each other down many times over.
# One worker per core, at most 4 (each holds a simulator and torch, 1-2 GB).
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); [ "$$n" -gt 4 ] && n=4; echo $$n)

test: setup
	OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1} $(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile --durations=25

test-fast: setup
	$(PY) -m pytest -m "not slow"

# The pipeline's quick preset on PickCube: demos -> fine-tune -> fit LLMD -> calibrate ->
# scored collection over ID + OOD suites -> replayed baselines -> report (cached stages).
demo: setup
	$(VENV)/bin/vlafail pipeline quick

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: setup
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

bench: setup
	@for b in benchmarks/bench_*.py; do m=$$(basename $$b .py); echo "== $$m"; $(PY) -m benchmarks.$$m || exit 1; done

clean:
	rm -rf $(VENV) $(LR_VENV) .pytest_cache .ruff_cache .hypothesis runs
