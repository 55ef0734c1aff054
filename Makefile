# Quick start: `make demo` and `make test` each set up .venv and install what they need.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO := demo-output

.PHONY: demo test test-min bench clean system-deps

$(VENV)/.installed: pyproject.toml
	@sh scripts/ensure-system-deps.sh
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,dask,parquet]'
	@touch $@

system-deps:
	@sh scripts/ensure-system-deps.sh

test: $(VENV)/.installed
	@sh scripts/ensure-system-deps.sh
	$(PY) -m pytest -q

demo: $(VENV)/.installed
	@sh scripts/ensure-system-deps.sh
	@mkdir -p $(DEMO)
	$(VENV)/bin/pointface fit data/kinect2-faces/person01_07.png --json $(DEMO)/real.json --plot $(DEMO)/real.png
	$(VENV)/bin/pointface synth $(DEMO)/scan.png --seed 7
	$(VENV)/bin/pointface fit $(DEMO)/scan.png --json $(DEMO)/fit.json --mesh $(DEMO)/fit.ply --plot $(DEMO)/fit.png
	@echo "demo: fitted a real Kinect v2 frame (real.json, real.png) and a synthetic scan (scan.png, fit.json, fit.ply, fit.png) in $(DEMO)/"

# The same tests against the oldest versions pyproject.toml allows (scripts/min-versions.txt).
MIN_VENV ?= .venv-min
test-min:
	@sh scripts/ensure-system-deps.sh
	$(PYTHON) -m venv $(MIN_VENV)
	$(MIN_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(MIN_VENV)/bin/python -m pip install --quiet -c scripts/min-versions.txt -e '.[test]'
	$(MIN_VENV)/bin/python -m pytest -q

bench: $(VENV)/.installed
	$(PY) benchmarks/fit_methods.py

clean:
	rm -rf $(VENV) $(MIN_VENV) $(DEMO) .pytest_cache
