# The two commands of the README: `make demo` (main job) and `make test` (test suite).
# Both create .venv if missing and install torch==2.13.0 (CPU build) before anything that pulls torch.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench rl docs install clean clear-numba-cache

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[all]'
	touch $(STAMP)

install: $(STAMP)

# the lab's main job: reproduce the thesis, a short Bayesian tune (a few minutes; SQLite in
# out/tune.db, a rerun resumes and --overwrite replaces the table), export the table (C header, CSV, K_A(f) fit), compare tables
demo: $(STAMP)
	$(BIN)/piezo-lab evaluate --baseline thesis --json out/thesis.json --plots out/plots --overwrite
	$(BIN)/piezo-lab tune --preset demo --out out/table.json --overwrite
	$(BIN)/piezo-lab export out/table.json --format c-header --out out/gains.h --overwrite
	$(BIN)/piezo-lab export out/table.json --format csv --out out/gains.csv --fit-ka --overwrite
	$(BIN)/piezo-lab compare thesis out/table.json tuners/data/bo_table.json tuners/data/bo_schedule_table.json \
		tuners/data/rl_ppo_table.json --grid --json out/compare.json --plots out/plots --overwrite

# the shipped RL table's training run (docs/RL.md: PPO, 1.8M bandit episodes, ~25 min on 2 cores).
# Watch it: $(BIN)/tensorboard --logdir out/tb. A checkpoint every 200k steps in out/rl_ppo_table_checkpoints;
# after a kill, `make rl RESUME=1` continues from the newest one (plain `make rl` starts afresh and replaces them)
rl: $(STAMP)
	$(BIN)/piezo-lab train --algo ppo --timesteps 1800000 --n-envs 64 --n-steps 16 --batch-size 256 \
		--net-arch 64,64 --log-std-init -0.5 --squash --ki-gamma 0.75:0.95 --prior thesis --residual-map stretch \
		--min-margin 0.2 --margin-penalty 20 --margin-slack 0.005 \
		--amplitude 1.2:1.2 --reward-weight sync=0.1 --stair-hz 1 \
		--breakpoints 10,15,20,30,45,60,80,100,150,200 --progress-every 100000 --seed 2 \
		--tensorboard out/tb --checkpoint-every 200000 $(if $(RESUME),--resume out/rl_ppo_table_checkpoints) \
		--out out/rl_ppo_table.json --weights out/rl_ppo_policy.pt --json out/rl_ppo_eval.json --overwrite
	$(BIN)/piezo-lab compare thesis tuners/data/bo_table.json out/rl_ppo_table.json --json out/compare_rl.json --overwrite

# numba's disk cache does not notice edits to inlined helpers in other files: start clean
clear-numba-cache:
	find piezo_env baselines tuners -name '*.nbi' -delete -o -name '*.nbc' -delete

test: $(STAMP) clear-numba-cache
	$(BIN)/python -m pytest

# the API reference from the docstrings (Sphinx, warnings are errors, as in tests/test_docs.py): out/docs/index.html
docs: $(STAMP)
	$(BIN)/python -m sphinx -b html -W --keep-going -q -d out/.docs-doctrees docs/api out/docs

bench: $(STAMP)
	$(BIN)/piezo-lab bench --json out/bench.json --overwrite

clean:
	rm -rf $(VENV) out .pytest_cache
