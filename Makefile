# The commands people type. `make collect` and `make test` each do all set-up on a fresh machine.
PY      := .venv/bin/python
GRID    ?= grids/5x5.yaml
RUN     ?=
RECORDINGS ?= recordings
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

# Every segment (flight.rrd, flight.2.rrd, ...) of RUN, or of the run under RECORDINGS flown last.
replay: setup
	@$(PY) -m collector.flightlog $(or $(RUN),$(RECORDINGS))

# Three training sessions and one test session flown in the simulator, then every experiment.
evaluate: setup
	for s in 0 1 2 3; do test -d recordings/sim_s$$s || .venv/bin/collect --grid $(GRID) --session $$s --quiet \
	  --no-rerun --out recordings/.tmp_s$$s && mv recordings/.tmp_s$$s/* recordings/sim_s$$s && rmdir recordings/.tmp_s$$s; done
	.venv/bin/localize evaluate --train recordings/sim_s0 recordings/sim_s1 recordings/sim_s2 \
	  --test recordings/sim_s3 --out $(REPORT)

# The same experiments on sessions made straight from the simulated world (no flight, 200 frames per point): faster.
demo: setup
	for s in 0 1 2 3; do test -d recordings/demo_s$$s || .venv/bin/localize simulate --grid $(GRID) --session $$s \
	  --frames 200 --name demo_s$$s --out recordings; done
	.venv/bin/localize evaluate --train recordings/demo_s0 recordings/demo_s1 recordings/demo_s2 \
	  --test recordings/demo_s3 --out reports/demo

clean:
	rm -rf .venv .pytest_cache .ruff_cache
