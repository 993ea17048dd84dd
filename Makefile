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

# State SAC on the Fixed valve until its first evaluation with success >= 0.8, then an evaluation
# video and eval.json. Seeds 0-4 each solve within the budget (README, "Results").
SEED  ?= 0
STEPS ?= 60000
OUT   ?= runs/make-train-seed$(SEED)

.PHONY: train test bench install clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH)
	$(PIP) install -q -e '.[test]'
	touch $@

install: $(VENV)/.installed

train: install
	@if [ -f $(OUT)/config.json ]; then echo "$(OUT) holds a run: continuing it (rm -r $(OUT) to start over)"; fi
	$(VENV)/bin/dexsac train --algo sac --obs state --env dexsac/ValveTurnFixed-v0 \
		--steps $(STEPS) --seed $(SEED) --out $(OUT) --eval-every 2500 --eval-episodes 10 --stop-at-success 0.8 \
		--torch-threads 2 $$(test -f $(OUT)/config.json && echo --resume)
	$(VENV)/bin/dexsac eval $(OUT) --episodes 3 --video $(OUT)/videos/eval.mp4 --json $(OUT)/eval.json > /dev/null
	@echo "evaluation: $(OUT)/eval.json, video: $(OUT)/videos/eval.mp4"

test: install
	$(PY) -m pytest -q

# BENCHMARKS.md, in its order: throughput (minutes), the slow learning checks, then the state
# time-to-solve compare of SAC and PPO (5 seeds, about 40 minutes on 2 cores) and the peers beside it
# (sb3-contrib CrossQ and SB3 SAC, 5 seeds each, one to two hours).
bench: install
	$(PIP) install -q -e '.[test,bench]'
	$(PY) benchmarks/env_throughput.py
	$(PY) benchmarks/kernels.py
	$(PY) benchmarks/sac_throughput.py
	$(PY) benchmarks/resume_memory.py
	$(PY) -m pytest -q -m slow
	$(VENV)/bin/dexsac compare --env dexsac/ValveTurnFixed-v0 --obs state --algos sac ppo --seeds 5 \
		--steps 300000 --eval-every 2500 --eval-episodes 10 --stop-when-solved --out runs/compare-valve-state
	$(PY) benchmarks/peers.py --seeds 5 --steps 100000 --out runs/peers --dexsac runs/compare-valve-state

clean:
	rm -rf $(VENV) runs build *.egg-info
