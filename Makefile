# Quick start: `make demo` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Debian packages: headless rendering (EGL through Mesa llvmpipe; OSMesa as fallback), and
# openssl for `estimator certs` (TLS certificate sets; the TLS tests make them).
APT_PKGS := libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libosmesa6 libglu1-mesa openssl
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test lint bench clean apt data model install-check

setup: $(STAMP)

apt:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml | apt
	@$(MAKE) --no-print-directory apt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,ray]'  # ray: the tests of --executor ray
	touch $(STAMP)

# The shipped default estimator (compact RCNN, case III-A); `make model` reproduces it.
MODEL := models/rcnn_compact_IIIA.json

demo: setup
	@if [ -f $(MODEL) ]; then \
	  $(VENV)/bin/teleop run scenarios/push.toml --estimator rcnn --model $(MODEL) --out out/demo; \
	else \
	  echo "no $(MODEL): using the oracle estimator"; \
	  $(VENV)/bin/teleop run scenarios/push.toml --estimator oracle --out out/demo; \
	fi

# Default dataset recipe (docs/dataset.md): 120 training episodes + 16 held-out test episodes.
data: setup
	$(VENV)/bin/teleop record scenarios/record_push.toml scenarios/record_pull.toml \
	  --episodes 120 --seed 0 --workers 2 --out data/train
	$(VENV)/bin/teleop record scenarios/record_push.toml scenarios/record_pull.toml \
	  --episodes 16 --seed 1 --workers 2 --test-set --out data/test

# The shipped models (docs/training.md): compact RCNN III-A, and the baselines it is compared to.
# --overwrite: they replace the shipped files (an interrupted RCNN run goes on with the same
# command and --resume in place of --overwrite).
model: setup
	$(VENV)/bin/estimator train --data data/train --case III --loss A --backbone compact \
	  --preset cpu --train-preprocessing realtime --tool-position-jitter 0.004 --seed 0 \
	  --threads 2 --overwrite --out models/rcnn_compact_IIIA
	$(VENV)/bin/estimator train --data data/train --case I --loss A --preset cpu \
	  --train-preprocessing realtime --seed 0 --threads 2 --overwrite --out models/tool_lstm_IA
	$(VENV)/bin/estimator train --data data/train --case armax --seed 0 --overwrite \
	  --out models/armax

test: setup
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check . && $(VENV)/bin/mypy
	$(VENV)/bin/lint-imports
	$(PY) -m pytest

lint: setup
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check . && $(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

# The installed package, not the checkout: build the wheel (`pip install .`, not editable)
# into a fresh venv and run a shipped scenario with the shipped model from another folder.
WHEEL_VENV := build/wheel-venv
install-check:
	rm -rf $(WHEEL_VENV)
	$(PYTHON) -m venv $(WHEEL_VENV)
	$(WHEEL_VENV)/bin/python -m pip install -q .
	run=$$(mktemp -d) && venv=$$(cd $(WHEEL_VENV) && pwd) && cd $$run && \
	  $$venv/bin/teleop run scenarios/push.toml --estimator rcnn --out out/push --quiet && \
	  test -s out/push/report.json && rm -rf $$run

bench: setup
	for b in bench/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) out
