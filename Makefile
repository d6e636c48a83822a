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

test: $(VENV)/.installed-test browser-deps
	$(PY) -m pytest

# PyTorch-CPU + transformers parity of the DINOv2 loader (heavy; not part of `make test`).
test-parity: $(VENV)/.installed-test
	$(PIP) install -q -e '.[test,parity]'
	$(PY) -m pytest tests/parity

clean:
	rm -rf $(VENV) results .pytest_cache .hypothesis
