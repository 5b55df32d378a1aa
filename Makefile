# The two commands of the README: `make demo` (main job) and `make test` (test suite).
# Both create .venv if missing and install torch==2.13.0 (CPU build) before anything that pulls torch.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench install clean clear-numba-cache

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[all]'
	touch $(STAMP)

install: $(STAMP)

# the lab's main job: reproduce the thesis, a short Bayesian tune (a few minutes; SQLite in
# out/tune.db, a rerun resumes), export the table (C header, CSV, K_A(f) fit), compare tables
demo: $(STAMP)
	$(BIN)/piezo-lab evaluate --baseline thesis --json out/thesis.json --plots out/plots
	$(BIN)/piezo-lab tune --preset demo --out out/table.json
	$(BIN)/piezo-lab export out/table.json --format c-header --out out/gains.h
	$(BIN)/piezo-lab export out/table.json --format csv --out out/gains.csv --fit-ka
	$(BIN)/piezo-lab compare thesis out/table.json tuners/data/bo_table.json --json out/compare.json --plots out/plots

# numba's disk cache does not notice edits to inlined helpers in other files: start clean
clear-numba-cache:
	find piezo_env -name '*.nbi' -delete -o -name '*.nbc' -delete

test: $(STAMP) clear-numba-cache
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/piezo-lab bench --json out/bench.json

clean:
	rm -rf $(VENV) out .pytest_cache
