# The commands people type. `make collect` and `make test` each do all set-up on a fresh machine.
PY      := .venv/bin/python
GRID    ?= grids/5x5.yaml
RUN     ?= $(lastword $(sort $(wildcard recordings/*/)))
REPORT  ?= reports/latest

.PHONY: setup test lint bench collect quick replay evaluate demo clean

setup: .venv/.installed

.venv/.installed: requirements.txt pyproject.toml
	python3 -m venv .venv
	.venv/bin/pip install --upgrade --quiet pip
	.venv/bin/pip install --quiet -r requirements.txt
	.venv/bin/pip install --quiet --no-deps djitellopy==2.5.0
	.venv/bin/pip install --quiet --no-deps --no-build-isolation -e .
	-.venv/bin/rerun analytics disable >/dev/null 2>&1
	touch $@

test: setup
	$(PY) -m pytest -q

lint: setup
	.venv/bin/ruff check .

bench: setup
	$(PY) bench/run_all.py

collect: setup
	.venv/bin/collect --grid $(GRID)

quick: setup
	.venv/bin/collect --grid grids/quick.yaml

replay: setup
	@test -n "$(RUN)" || (echo "no run under recordings/: make collect first, or make replay RUN=recordings/<run>"; exit 1)
	.venv/bin/rerun $(RUN)/flight.rrd

evaluate: setup
	$(PY) -m localization.demo --out $(REPORT)

demo: evaluate

clean:
	rm -rf .venv .pytest_cache .ruff_cache
