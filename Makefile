# One-command set-up: `make demo` and `make test` create .venv on first use.
PY ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test demo lint bench report clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install --quiet --upgrade pip
	$(VPY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(VPY) -m pytest

# Open loop (no controller) and then the adaptive LPV-MPC saving the same failure (case 3).
demo: $(STAMP)
	$(VPY) -m sitl.openloop --motor 1 --power 0.33 --duration 5
	$(VPY) -m sitl.run --case case3 --out out/demo

lint: $(STAMP)
	$(VPY) -m ruff check .

bench: $(STAMP)
	$(VPY) -m pip install --quiet -e '.[dev,bench]'
	$(VPY) bench/plant.py --json
	$(VPY) bench/integrators.py --json
	$(VPY) bench/closed_loop.py --json
	$(VPY) bench/mpc.py --json

# Reproduce the paper's experiments: writes docs/results.md and docs/figures/*.png.
report: $(STAMP)
	$(VPY) -m gcs_tools report

clean:
	rm -rf $(VENV) build *.egg-info
