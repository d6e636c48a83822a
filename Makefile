# Two commands: `make demo` and `make test`. Each installs what it needs into .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
DEMO_OUT ?= results/demo

.PHONY: demo test test-parity install install-test clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

# Re-install when pyproject.toml changes.
$(VENV)/.installed: pyproject.toml | $(PY)
	$(PIP) install -q -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(PY)
	$(PIP) install -q -e '.[test]'
	touch $@

install: $(VENV)/.installed
install-test: $(VENV)/.installed-test

demo: $(VENV)/.installed
	$(VENV)/bin/halo-jax benchmark --preset demo --out $(DEMO_OUT)

# The annotation tool's end-to-end test drives Debian's headless Chromium (root on CI).
.PHONY: browser-deps
browser-deps:
	@(command -v chromium && command -v chromedriver) >/dev/null || (apt-get update && apt-get install -y chromium chromium-driver)

# ROS 1 from Debian's own packages, for `halo-jax drive` / `sim-ros` and their tests (root on CI).
# Optional: where they cannot be installed the ROS tests skip and say why.
ROS_PACKAGES := ros-base python3-rospy python3-sensor-msgs python3-geometry-msgs python3-nav-msgs python3-rosbag
.PHONY: ros-deps
ros-deps:
	@(command -v roscore && command -v rosbag && test -d /usr/lib/python3/dist-packages/rospy) >/dev/null \
		|| (apt-get update && apt-get install -y --no-install-recommends $(ROS_PACKAGES)) \
		|| echo "ros-deps: ROS 1 not installed; the ROS tests will skip"

test: $(VENV)/.installed-test browser-deps ros-deps
	$(PY) -m pytest

# PyTorch-CPU + transformers parity of the DINOv2 loader (heavy; not part of `make test`).
test-parity: $(VENV)/.installed-test
	$(PIP) install -q -e '.[test,parity]'
	$(PY) -m pytest tests/parity

clean:
	rm -rf $(VENV) results .pytest_cache .hypothesis
