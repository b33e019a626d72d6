# SECL pipeline. `make demo` runs the main job end to end; `make test` runs the test suite.
# Both install what they need first (scripts/install.sh: Vulkan driver, .venv, torch==2.13.0).
PROFILE ?= default
PREFECT_PORT ?= 4200
MLFLOW_PORT ?= 5000
export PROFILE PREFECT_PORT MLFLOW_PORT
PY := .venv/bin/python

.PHONY: install demo stop status test test-fast bench checkpoint settings

install:
	@bash scripts/install.sh

demo: install
	@bash scripts/demo.sh

stop:
	@bash scripts/services.sh stop

status:
	@bash scripts/services.sh status

test: install
	$(PY) -m pytest -q -ra

test-fast: install
	$(PY) -m pytest -q -ra -m "not sim and not e2e"

bench: install
	$(PY) -m bench.rollout
	$(PY) -m bench.round

settings: install
	$(PY) -m envs list $(if $(GRID),$(GRID),default)

# Regenerates tests/data/smoke_policy (the small committed checkpoint the tests deploy).
checkpoint: install
	$(PY) -m sentinel.offline --grid smoke --demos 40 --steps 3000 --out tests/data/smoke_policy
