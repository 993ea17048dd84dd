# Each target creates .venv and installs what it needs when it is missing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
# The pinned pair lies on this project's machines' disk; pip takes it from there.
TORCH  := torch==2.14.1 torchvision==0.29.1
# Two cores: one torch thread per process by default leaves the other core to MuJoCo / workers;
# `make train`, alone on the machine, asks for two.
export OMP_NUM_THREADS ?= 1

# State SAC on the valve: ~8 minutes on 2 cores (SAC solved it in 35k-47.5k steps over 3 seeds).
STEPS ?= 50000
OUT   ?= runs/make-train

.PHONY: train test bench install clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH)
	$(PIP) install -q -e '.[test]'
	touch $@

install: $(VENV)/.installed

train: install
	@if [ -f $(OUT)/metrics.csv ]; then echo "$(OUT) holds a run: continuing it (rm -r $(OUT) to start over)"; fi
	$(VENV)/bin/dexsac train --algo sac --obs state --env dexsac/ValveTurnFixed-v0 \
		--steps $(STEPS) --seed 0 --out $(OUT) --eval-every 5000 --eval-episodes 10 --torch-threads 2 \
		$$(test -f $(OUT)/metrics.csv && echo --resume)
	$(VENV)/bin/dexsac eval $(OUT) --episodes 3 --video $(OUT)/videos/eval.mp4 --json $(OUT)/eval.json

test: install
	$(PY) -m pytest -q

# Throughput figures (minutes), the slow learning checks (Pendulum SAC, InvertedPendulum PPO),
# then state SAC's time to solve the valve over 3 seeds (about an hour on 2 cores).
bench: install
	$(PIP) install -q -e '.[test,bench]'
	$(PY) benchmarks/env_throughput.py
	$(PY) benchmarks/sac_throughput.py
	$(PY) -m pytest -q -m slow
	$(PY) benchmarks/sac_learning.py --obs state --seeds 3

clean:
	rm -rf $(VENV) runs build *.egg-info
