# Two commands do all the set-up on a fresh machine:
#   make demo   - build the venv, replay a bundled attacked drive, print alerts, write out/demo.png
#   make test   - build the venv, run every test tier (unit, golden replay, real data, live, vcan)
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python

.PHONY: demo test test-fast test-vcan results matrix fixtures bench clean

$(VENV)/.stamp: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[plot,test]'
	touch $@

demo: $(VENV)/.stamp
	$(VENV)/bin/canspoofd demo

test: $(VENV)/.stamp
	$(PY) -m pytest -q
	$(MAKE) test-vcan

# Everything but the vcan tier: the quick loop while developing.
test-fast: $(VENV)/.stamp
	$(PY) -m pytest -q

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

clean:
	rm -rf $(VENV) out
