# One-command setup and tests; see README.md.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test test-all demo clean

setup: $(STAMP)

# Re-installs only when pyproject.toml changes, so a second `make setup` is instant.
$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run 'make PYTHON=/path/to/python3.11'"; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

test: setup
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m pytest -m "not slow" -q

test-all: setup
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m pytest -q

# The whole pipeline on the embedded default (synthetic corpus, CPU); writes demo-out/.
demo: setup
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m clients.demo

clean:
	rm -rf demo-out .pytest_cache
