# One-command setup and tests; see README.md.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup lint test test-all test-docker browser demo real-music clean

setup: $(STAMP)

# Re-installs only when pyproject.toml changes, so a second `make setup` is instant.
$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run 'make PYTHON=/path/to/python3.11'"; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

lint: setup
	$(PY) -m ruff check .

test: lint
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m pytest -m "not slow" -q

test-all: lint
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m pytest -q

# `docker compose up` for real (tests/e2e/test_docker_compose.py, minutes; the first build downloads
# PyPI's torch): prepare.sh gets a daemon, a compose and a local base image (or says why not, and the
# test skips with that reason); stop.sh stops the dockerd that prepare.sh started, pass or fail.
test-docker: setup
	bash docker/e2e/prepare.sh
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m pytest -m docker -q tests/e2e/test_docker_compose.py; status=$$?; bash docker/e2e/stop.sh; exit $$status

# Debian's Chromium for the browser test of evaluate's index.html (tests/clients/rl/test_evaluate.py),
# which skips, saying so, without one. Nothing to do when it is there; apt-get needs root.
browser:
	@if [ -x /usr/bin/chromium ]; then echo "chromium: /usr/bin/chromium"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		DEBIAN_FRONTEND=noninteractive apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium; \
	else echo "warning: no /usr/bin/chromium and no root apt-get to install it; the browser test will skip"; fi

# The whole pipeline on the embedded default (synthetic corpus, CPU); writes demo-out/.
demo: setup
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m clients.demo

# Real songs with reference beats (Debian's Frets on Fire song packages: song stems + tempo maps),
# fetched with apt only by this explicit target, never by the tests; 60-s excerpts in demo-out/real-music/.
FOF_PACKAGES := fretsonfire-songs-sectoid fretsonfire-songs-muldjord
real-music: setup
	@mkdir -p data/fof
	@cd data/fof && for p in $(FOF_PACKAGES); do \
		ls $${p}_*.deb >/dev/null 2>&1 || apt-get download $$p || { echo "error: could not download $$p with apt-get; put its .deb in data/fof/"; exit 1; }; \
		dpkg-deb -x $${p}_*.deb root; \
	done
	$(PY) -m dance.data.real_music --songs data/fof/root/usr/share/games/fretsonfire/data/songs/sectoid --out demo-out/real-music/sectoid
	$(PY) -m dance.data.real_music --songs data/fof/root/usr/share/games/fretsonfire/data/songs/muldjord --out demo-out/real-music/muldjord

clean:
	rm -rf demo-out .pytest_cache
