# tsc-ros: every target sets up .venv from the pinned constraints first.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test venv bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (tsc-ros needs Python 3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[sim,train,test,record,plot,cluster]'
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
	$(PY) -m tsc_ros.plot $(DEMO)/run.mcap --out $(DEMO)/plots --fcd $(DEMO)/fcd.xml

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(PY) bench/sim_speed.py

clean:
	rm -rf $(VENV) .cache $(DEMO)
