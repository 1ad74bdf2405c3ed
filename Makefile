# Two entry points: `make demo` (set up, then collect -> train -> evaluate on Reacher-v5) and `make test`
# (`make test-fast`: the quick subset; `make lint`: ruff).
# Both create .venv on first use; torch comes from the CPU wheel (torch==2.13.0), never a CUDA download.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
SEQRL := $(VENV)/bin/seqrl
THREADS ?= 1  # one torch thread: robust when the machine is shared; `make demo THREADS=2` on an idle one

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test]"
	touch $@

install: $(VENV)/.installed

# Reacher-v5 data from the scripted expert (Gaussian action noise 0.1) at three proportional gains: x1 is the
# expert, x3 and x8 over-drive the joints (graded quality, like D4RL's checkpoints). Then a small DT for a few
# minutes on the CPU, evaluated at a low, a middle and a high target.
demo: $(VENV)/.installed
	rm -rf data/demo-reacher-* models/demo-reacher-dt
	$(SEQRL) collect --env Reacher-v5 --policy expert:0.1 --expert-gain 1 --episodes 150 --seed 1000 --out data/demo-reacher-gain1 > /dev/null
	$(SEQRL) collect --env Reacher-v5 --policy expert:0.1 --expert-gain 3 --episodes 150 --seed 3000 --out data/demo-reacher-gain3 > /dev/null
	$(SEQRL) collect --env Reacher-v5 --policy expert:0.1 --expert-gain 8 --episodes 150 --seed 8000 --out data/demo-reacher-gain8 > /dev/null
	$(SEQRL) data merge data/demo-reacher-gain1 data/demo-reacher-gain3 data/demo-reacher-gain8 --out data/demo-reacher-mixed
	$(SEQRL) train --dataset data/demo-reacher-mixed --out models/demo-reacher-dt --steps 2000 --warmup-steps 200 \
		--lr 3e-4 --embed-dim 64 --n-layer 2 --context-len 10 --return-scale 10 --threads $(THREADS) --log-every 500
	$(SEQRL) eval models/demo-reacher-dt --target -40 --target -20 --target -5 --episodes 30 --threads $(THREADS) \
		--json models/demo-reacher-dt/eval.json

test: $(VENV)/.installed
	$(PY) -m pytest -q tests

# the quick subset (no multi-process, TT command-line or diagnose end-to-end runs)
test-fast: $(VENV)/.installed
	$(PY) -m pytest -q -m "not slow" tests

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check seqrl tests bench train.py eval.py

.PHONY: install demo test test-fast lint
