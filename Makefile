# One-command set-up: `make demo` and `make test` create .venv on first use.
PY ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test demo lint bench report dialect clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install --quiet --upgrade pip
	$(VPY) -m pip install --quiet -e '.[dev]'
	$(VPY) -m pip install --quiet --no-deps MAVProxy==1.8.75
	touch $(STAMP)

# Two lanes on two cores (tests/conftest.py): the process tests one at a time, the in-process ones beside them.
test: $(STAMP)
	$(VPY) -m pytest -n 2 --dist loadgroup

# Open loop (no controller), the adaptive LPV-MPC saving the same failure in process (case 3),
# then the whole flight stack: plant + autopilot processes, a ground station takes off, injects
# a motor failure over MAVLink, records, lands; plots and metrics from the recorded flight.
demo: $(STAMP)
	$(VPY) -m sitl.openloop --motor 1 --power 0.33 --duration 5
	$(VPY) -m sitl.run --case case3 --out out/demo
	$(VPY) -m gcs_tools.demo --out out/demo

lint: $(STAMP)
	$(VPY) -m ruff check .

bench: $(STAMP)
	$(VPY) -m pip install --quiet -e '.[dev,bench]'
	$(VPY) bench/plant.py --json
	$(VPY) bench/integrators.py --json
	$(VPY) bench/closed_loop.py --json
	$(VPY) bench/mpc.py --json
	$(VPY) bench/can_bus.py --json
	$(VPY) bench/two_process.py --json
	$(VPY) bench/step_profile.py --json

# Reproduce the paper's experiments: writes docs/results.md and docs/figures/*.png.
report: $(STAMP)
	$(VPY) -m gcs_tools report

# PROTOCOL_VERSION (300) and COMPONENT_METADATA (397), which pymavlink 2.4.50 does not define: regenerate
# autopilot/gcs/dialect/protocol_version.py and component_metadata.py from their XML with pymavlink's mavgen.
# Run as a script, so it works even when a module it rewrites is broken.
dialect: $(STAMP)
	$(VPY) autopilot/gcs/dialect/regenerate.py

clean:
	rm -rf $(VENV) build *.egg-info
