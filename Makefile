# SECL pipeline. `make demo` runs the main job end to end; `make test` runs the test suite.
# Both install what they need first (scripts/install.sh: Vulkan driver, .venv, torch==2.13.0).
PROFILE ?= default
PREFECT_PORT ?= 4200
MLFLOW_PORT ?= 5000
# MLflow's tracking store: sqlite (a file under .secl/mlflow) or postgres (a private PostgreSQL
# cluster on 127.0.0.1, port SECL_PG_PORT (default 5433), that scripts/services.sh creates and stops).
BACKEND ?= sqlite
export PROFILE PREFECT_PORT MLFLOW_PORT BACKEND
PY := .venv/bin/python

.PHONY: install demo stop status test test-fast lint bench bench-sentinel checkpoint settings

install:
	@bash scripts/install.sh

demo: install
	@bash scripts/demo.sh

stop:
	@bash scripts/services.sh stop

status:
	@bash scripts/services.sh status

# The whole suite (unit, real-simulation integration, end to end, browser); `--durations` names the slow ones.
# Modules run on TEST_WORKERS parallel pytest-xdist workers, longest first (tests/conftest.py): most of
# the end-to-end module's time is spent waiting on the Prefect worker, so 3 workers fit 2 cores.
TEST_WORKERS ?= 3
test: install
	$(PY) -m pytest -q -ra -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=15

# Unit tests only: no simulation, no Prefect or MLflow server, no Dask cluster.
test-fast: install
	$(PY) -m pytest -q -ra -m "not sim and not e2e and not server and not gpu"

lint: install
	$(PY) -m ruff check envs sentinel flows reports bench tests

# Rollout throughput and round time (docs/benchmarks.md); bench.gpu needs CUDA.
bench: install
	$(PY) -m bench.profile
	$(PY) -m bench.rollout
	$(PY) -m bench.sequential
	$(PY) -m bench.round --profile default

settings: install
	$(PY) -m envs list $(if $(GRID),$(GRID),default)

# Regenerates tests/data/smoke_policy (the small committed checkpoint the tests deploy): EC-Gen
# data in the ecgen grid (about 3 min on 2 cores), then 3000 L_DCoT steps (about 17 min).
# `make checkpoint SEED=1 CHECKPOINT=tests/data/w_base_seed1`: the second W_base (EC-Gen and training seed 1), for bench.secl --checkpoint.
SEED ?= 0
CHECKPOINT ?= tests/data/smoke_policy
checkpoint: install
	$(PY) -m sentinel.offline --data .secl/ecgen-checkpoint-$(SEED) --episodes 125 --steps 3000 --seed $(SEED) --out $(CHECKPOINT)

# Latency, monitor and ablation benchmarks of the Sentinel policy (docs/benchmarks.md).
bench-sentinel: install
	$(PY) -m bench.latency
	$(PY) -m bench.monitor
