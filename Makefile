# diffrig: developer entry points.
#
#   make setup   create .venv (if missing) and install diffrig editable with its dev extra
#   make demo    rig, skin and animate the bundled demo character into out/demo/character.glb
#   make test    run the test suite (pytest; non-zero exit on any failure); without ../shared/data the
#                tests run on the small corpus in tests/data/ and skip those that need more
#   make wheel   build dist/diffrig-*.whl (the viewer and its three.js files inside; no npm at run time)
#   make bench   run the benchmarks (rigging, skinning, retargeting, batch) and update README.md
#   make clean   remove outputs and caches (keeps .venv; `make distclean` removes it too)
#
# Needs only python3 (>= 3.11) with pip and venv; everything else is installed into .venv.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

DEMO_MESH := src/diffrig/data/default.obj
DEMO_CLIP := src/diffrig/data/default_clip.bvh
DEMO_OUT  := out/demo

.DEFAULT_GOAL := help
.PHONY: help setup demo test wheel bench clean distclean

help:
	@echo "targets: setup demo test wheel bench clean distclean"

# The interpreter of the virtualenv stands for "the venv exists". If creating it fails half-way,
# drop the interpreter link so that the next run tries again instead of using a venv without pip.
$(PY):
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "diffrig needs Python >= 3.11, $(PYTHON) is " + sys.version.split()[0])'
	@echo "creating $(VENV) with $(PYTHON)"
	@$(PYTHON) -m venv $(VENV) || { rm -f $(PY); echo "error: '$(PYTHON) -m venv' failed (on Debian/Ubuntu: apt-get install python3-venv)" >&2; exit 1; }

# Reinstall only when pyproject.toml changes (or the venv is new). Order-only on $(PY), so the
# interpreter's timestamp does not trigger a reinstall. The stamp is written after a successful install.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[dev]'
	@touch $@

# The viewer's npm packages (three, lil-gui, and the Khronos glTF validator used by the tests),
# installed from the lockfile. Skipped with a note when npm is missing.
NPM_STAMP := viewer/node_modules/.installed
$(NPM_STAMP): viewer/package-lock.json
	@if command -v npm >/dev/null; then npm ci --prefix viewer --no-audit --no-fund && touch $@; \
	else echo "note: npm not found; the viewer and the glTF validator tests will be skipped" >&2; fi

setup: $(STAMP) $(NPM_STAMP)

demo: setup
	$(VENV)/bin/diffrig rig $(DEMO_MESH) -o $(DEMO_OUT)
	$(VENV)/bin/diffrig animate $(DEMO_OUT) $(DEMO_CLIP)
	@test -f $(DEMO_OUT)/character.glb
	@echo "demo output: $(DEMO_OUT)/ (rig.json, weights.npz, character.glb with one animation)"
	@echo "to see it:   $(VENV)/bin/diffrig view $(DEMO_OUT)/character.glb"

# PYTEST_ARGS: extra pytest arguments (.ci/run passes the tests its clone-path run left to do)
test: setup
	$(PY) -m pytest -q $(PYTEST_ARGS)

# The wheel copies the viewer's page, scripts and the npm files they import (setup.py), so the npm
# packages must be installed; built with the venv's pinned setuptools, offline.
wheel: setup
	@test -f viewer/node_modules/three/build/three.module.js || { echo "error: viewer/node_modules is missing (npm not found?); the wheel needs the viewer's three.js" >&2; exit 1; }
	rm -rf dist
	$(PY) -m pip wheel --no-deps --no-build-isolation --no-index -w dist .
	@ls dist/*.whl

bench: setup
	$(PY) benchmarks/bench_rig.py --readme
	$(PY) benchmarks/bench_skin.py --readme
	$(PY) benchmarks/bench_motion.py --readme
	$(PY) benchmarks/bench_batch.py

clean:
	rm -rf out build dist .pytest_cache .jax_cache test-artifacts src/*.egg-info
	find . -path ./$(VENV) -prune -o -type d -name __pycache__ -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
