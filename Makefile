# DREAM entry points. `make demo` and `make test` work on a fresh machine: they install what is
# missing (Debian packages, a cached MinIO binary, the Python venv) and reuse it afterwards.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
EXTRAS ?= api,worker,dev
comma := ,
# The hashed lock of the extras installed (`make lock` writes one per image's set of extras).
LOCK := requirements/$(subst $(comma),-,$(EXTRAS)).txt
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml $(LOCK) 2>/dev/null | sha256sum | cut -c1-12)-$(subst $(comma),_,$(EXTRAS))
# Linux x86_64, CPython 3.11, glibc >= 2.35 (open3d's wheels): the images and the dev machines.
LOCK_COMPILE = $(VENV)/bin/uv pip compile --quiet --generate-hashes --python-version 3.11 \
	--python-platform x86_64-manylinux_2_35 --custom-compile-command 'make lock' $(LOCK_ARGS)
SERVICES_DIR ?= /tmp/dream-services
DEMO_DIR ?= build/demo
PYTEST_ARGS ?=

.PHONY: help setup deps deps-embedded venv lock services services-stop test test-slow unit demo bench lint clean

help:
	@echo "make demo      run a whole job embedded on the bundled synthetic capture"
	@echo "make test      install + start Postgres/Redis/MinIO on loopback, run the suite"
	@echo "make test-slow the tests marked slow (sweeps, whole object-capture jobs: an hour or more)"
	@echo "make services  start the servers for manual use: eval \"\$$(make -s services)\""
	@echo "make bench     run the benchmarks in bench/ (JSON under build/bench/)"
	@echo "make lint      ruff and the import contract (lint-imports)"
	@echo "make lock      re-resolve requirements/*.txt (hashed; LOCK_ARGS=--upgrade to bump)"

setup: deps venv

deps:
	@deploy/scripts/install-deps.sh

deps-embedded:
	@deploy/scripts/install-deps.sh --embedded

venv: $(STAMP)

# Every third-party package comes from the hashed lock (--require-hashes); the project itself is
# installed editable on top, without dependencies and with the locked setuptools.
$(STAMP): pyproject.toml $(LOCK)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) >&2
	@echo "setup: installing the project into $(VENV) (log: $(VENV)/install.log)" >&2
	@{ $(PY) -m pip install -q --require-hashes -r $(LOCK) && \
		$(PY) -m pip install -q --require-hashes --no-deps -r requirements/robosuite.txt && \
		$(PY) -m pip install -q --no-deps --no-build-isolation -e .; } \
		> $(VENV)/install.log 2>&1 || { tail -40 $(VENV)/install.log >&2; exit 1; }
	@rm -f $(VENV)/.installed-* && touch $@

$(LOCK):
	@echo "setup: no lock for EXTRAS=$(EXTRAS): run 'make lock' after adding it there" >&2; exit 1

# Re-resolve the locks from pyproject.toml, keeping every pin that still fits (the existing output
# is uv's preference); the smaller sets are constrained by the full one so all images agree.
lock:
	@test -x $(VENV)/bin/uv || $(PY) -m pip install -q 'uv>=0.9,<1'
	$(LOCK_COMPILE) pyproject.toml requirements/build.in --extra api --extra worker --extra dev \
		-o requirements/api-worker-dev.txt
	$(LOCK_COMPILE) pyproject.toml requirements/build.in --extra api --extra worker \
		-c requirements/api-worker-dev.txt -o requirements/api-worker.txt
	$(LOCK_COMPILE) pyproject.toml requirements/build.in --extra api \
		-c requirements/api-worker-dev.txt -o requirements/api.txt
	$(LOCK_COMPILE) --no-deps requirements/robosuite.in -o requirements/robosuite.txt

services: setup
	@if deploy/scripts/services.sh status $(SERVICES_DIR) >/dev/null 2>&1; then \
		echo "services: already running in $(SERVICES_DIR)" >&2; cat $(SERVICES_DIR)/env; \
	else deploy/scripts/services.sh start $(SERVICES_DIR); fi
	@set -a; source $(SERVICES_DIR)/env; set +a; $(VENV)/bin/dream db upgrade

services-stop:
	@deploy/scripts/services.sh stop $(SERVICES_DIR)

# The suite without the tests marked slow (CI's budget); the 25 slowest are listed at the end.
test: setup
	@deploy/scripts/run-tests.sh -m "not slow" --durations=25 $(PYTEST_ARGS)

test-slow: setup
	@deploy/scripts/run-tests.sh -m slow --durations=0 $(PYTEST_ARGS)

unit: venv
	@$(PY) -m pytest tests/unit -q $(PYTEST_ARGS)

DEMO_EXAMPLE ?= examples/block_into_bowl
DEMO_FRAMES ?= 120
DEMO_SOURCE_DEMOS ?= 10
DEMO_TARGET_DEMOS ?= 10
DEMO_WIDTH ?= 320
DEMO_HEIGHT ?= 240
DEMO_SPLAT_PRESET ?= demo

demo: deps-embedded venv
	@test -f $(DEMO_DIR)/capture/capture.mp4 || $(VENV)/bin/dream capture synth \
		--scene $(DEMO_EXAMPLE)/scene.json --out $(DEMO_DIR)/capture --seed 0 \
		--frames $(DEMO_FRAMES) > /dev/null
	@rm -rf $(DEMO_DIR)/run
	@$(VENV)/bin/dream run $(DEMO_DIR)/capture/capture.mp4 \
		--manifest $(DEMO_DIR)/capture/manifest.json --workdir $(DEMO_DIR)/run \
		--source-demos $(DEMO_SOURCE_DEMOS) --target-demos $(DEMO_TARGET_DEMOS) \
		--width $(DEMO_WIDTH) --height $(DEMO_HEIGHT) --splat-preset $(DEMO_SPLAT_PRESET)

bench: setup
	@$(PY) -m bench.sim --out build/bench/sim.json
	@deploy/scripts/run-with-services.sh $(PY) -m bench.backbone --out build/bench/backbone.json
	@deploy/scripts/run-with-services.sh $(PY) -m bench.operator --out build/bench/operator.json
	@deploy/scripts/run-with-services.sh $(PY) -m bench.hostile --out build/bench/hostile.json

lint: venv
	@$(VENV)/bin/ruff check services tests bench migrations
	@$(VENV)/bin/lint-imports --no-cache

clean:
	rm -rf build .dream dream-run
