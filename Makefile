# DREAM entry points. `make demo` and `make test` work on a fresh machine: they install what is
# missing (Debian packages, a cached MinIO binary, the Python venv) and reuse it afterwards.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
EXTRAS ?= api,worker,dev
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | sha256sum | cut -c1-12)-$(subst $(comma),_,$(EXTRAS))
comma := ,
SERVICES_DIR ?= /tmp/dream-services
DEMO_DIR ?= build/demo
PYTEST_ARGS ?=

.PHONY: help setup deps deps-embedded venv services services-stop test unit demo bench lint clean

help:
	@echo "make demo      run a whole job embedded on the bundled synthetic capture"
	@echo "make test      install + start Postgres/Redis/MinIO on loopback, run the suite"
	@echo "make services  start the servers for manual use: eval \"\$$(make -s services)\""
	@echo "make bench     run the benchmarks in bench/ (JSON under build/bench/)"
	@echo "make lint      ruff and the import contract (lint-imports)"

setup: deps venv

deps:
	@deploy/scripts/install-deps.sh

deps-embedded:
	@deploy/scripts/install-deps.sh --embedded

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) >&2
	@echo "setup: installing the project into $(VENV) (log: $(VENV)/install.log)" >&2
	@{ $(PY) -m pip install -q --upgrade pip && $(PY) -m pip install -q -e '.[$(EXTRAS)]' && \
		$(PY) -m pip install -q --no-deps 'robosuite==1.5.2'; } \
		> $(VENV)/install.log 2>&1 || { tail -40 $(VENV)/install.log >&2; exit 1; }
	@rm -f $(VENV)/.installed-* && touch $@

services: setup
	@if deploy/scripts/services.sh status $(SERVICES_DIR) >/dev/null 2>&1; then \
		echo "services: already running in $(SERVICES_DIR)" >&2; cat $(SERVICES_DIR)/env; \
	else deploy/scripts/services.sh start $(SERVICES_DIR); fi
	@set -a; source $(SERVICES_DIR)/env; set +a; $(VENV)/bin/dream db upgrade

services-stop:
	@deploy/scripts/services.sh stop $(SERVICES_DIR)

test: setup
	@deploy/scripts/run-tests.sh $(PYTEST_ARGS)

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
