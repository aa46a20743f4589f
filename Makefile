# tsc-ros: every target sets up .venv from the pinned constraints first.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast venv bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (tsc-ros needs Python 3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[sim,train,test,record,plot,cluster,field]'
	touch $(STAMP)

# The corridor on ROS 2: sim node + one controller process per intersection, lockstep, one
# simulated peak hour, the default controller (the shipped policy when present, else fixed),
# recorded as an MCAP bag; then its pictures (signal timing, queues, time-space diagram), whose
# paths are printed. Everything goes to $(DEMO)/.
DEMO   ?= demo-output
demo: $(STAMP)
	mkdir -p $(DEMO)
	$(PY) -m tsc_ros.bringup corridor.yaml --mode lockstep --scenario peak --duration 3600 \
		--record $(DEMO)/run.mcap --fcd $(DEMO)/fcd.xml --report $(DEMO)/report.json
	$(PY) -m sim_node.plot $(DEMO)/run.mcap --out $(DEMO)/plots --fcd $(DEMO)/fcd.xml

# The whole suite (CI runs this): everything on both cores, lockstep ROS runs included (their
# results do not depend on wall time; each pytest worker has a ROS domain of its own), then the
# tests with wall-clock deadlines (realtime runs; marker realtime) alone, one at a time.
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist worksteal -m "not realtime" tests
	$(PY) -m pytest -q -m realtime tests

# The unit and simulation tiers: no ROS process, nothing marked slow (tests/conftest.py: markers),
# on both cores.
test-fast: $(STAMP)
	$(PY) -m pytest -q -n 2 -m "not ros and not slow" tests

bench: $(STAMP)
	$(PY) bench/sim_speed.py

clean:
	rm -rf $(VENV) $(DEMO) build *.egg-info
