# Two commands do all the set-up on a fresh machine:
#   make demo   - build the venv, replay a bundled attacked drive, print alerts, write out/demo.png
#   make test   - build the venv, run every test tier (unit, golden replay, real data, live, vcan)
# and, while developing, make test-fast: the host tests not marked slow, about a minute.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python

.PHONY: demo test test-fast test-vcan results matrix fixtures bench fuzz soak clean

$(VENV)/.stamp: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[plot,test]'
	touch $@

demo: $(VENV)/.stamp
	$(VENV)/bin/canspoofd demo

# pytest-xdist workers for the host tiers: one per core (PYTEST_WORKERS=0 runs in this process).
# loadgroup keeps the tests that share a computation on one worker (tests/conftest.py).
PYTEST_WORKERS ?= auto
PYTEST_XDIST    = -n $(PYTEST_WORKERS) --dist loadgroup

# Every tier: all host tests, the slow ones included, then the vcan tier.
test: $(VENV)/.stamp
	$(PY) -m pytest -q $(PYTEST_XDIST)
	$(MAKE) test-vcan

# The quick loop while developing: the host tests not marked slow. --every-module fails the run
# unless these tests imported every module of the package (tests/conftest.py).
test-fast: $(VENV)/.stamp
	$(PY) -m pytest -q $(PYTEST_XDIST) -m "not slow" --every-module

test-vcan: $(VENV)/.stamp
	tests/vcan/run $(PY) -m pytest -q tests/vcan

results: $(VENV)/.stamp
	$(VENV)/bin/canspoofd evaluate --out out/results

matrix: $(VENV)/.stamp
	$(VENV)/bin/canspoofd evaluate --matrix --out out/matrix

fixtures: $(VENV)/.stamp
	bash vcan_fixtures/generate.sh

bench: $(VENV)/.stamp
	$(PY) bench/throughput.py

# Hostile input: a seeded campaign of 1,000,000 inputs (every hostile value the campaign knows, then
# a jump that must still be caught); progress on stderr, failures with a rerun command, non-zero on any.
FUZZ_INPUTS ?= 1000000
FUZZ_SEED   ?= 1
fuzz: $(VENV)/.stamp
	$(PY) tests/fuzz_campaign.py --inputs $(FUZZ_INPUTS) --seed $(FUZZ_SEED)

# 24 h of simulated driving through the live daemon at 10x real time (about 2.5 h; SOAK_HOURS=1 for a
# short one): RSS, descriptors and tasks every simulated minute, and the alarms against a replay.
SOAK_HOURS   ?= 24
SOAK_SPEEDUP ?= 10
soak: $(VENV)/.stamp
	$(PY) bench/soak.py --hours $(SOAK_HOURS) --speedup $(SOAK_SPEEDUP)

clean:
	rm -rf $(VENV) out
