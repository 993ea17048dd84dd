# Each target creates .venv and installs what it needs when it is missing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
# The pinned pair lies on this project's machines' disk; pip takes it from there.
TORCH  := torch==2.14.1 torchvision==0.29.1
# Two cores: one torch thread per process leaves the other core to MuJoCo / workers.
export OMP_NUM_THREADS ?= 1

STEPS ?= 20000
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
	$(VENV)/bin/dexsac train --algo sac --obs state --env dexsac/ValveTurnFixed-v0 \
		--steps $(STEPS) --seed 0 --out $(OUT) --eval-every 5000 --eval-episodes 5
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
