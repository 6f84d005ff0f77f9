# df3 — make help lists the targets.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: help install test demo tables lint clean

help:  ## list targets
	@grep -E '^[a-z]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-8s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)  ## create .venv and install df3 editable with the dev extra (idempotent)

test: $(STAMP)  ## run the test suite (CPU, under 10 minutes)
	$(BIN)/pytest -q -n 2  # two pytest-xdist workers: one after another the tests keep one of the two cores busy

demo: $(STAMP)  ## run the whole pipeline on the embedded default (synthetic world, shipped small ViT)
	$(BIN)/df3-demo

tables: $(STAMP)  ## the paper's Tables II and III on the embedded default (14 stage-2 runs in two one-thread lanes)
	BIN=$(BIN) bash experiments/tables.sh

lint: $(STAMP)  ## ruff
	$(BIN)/ruff check src tests

clean:  ## remove the venv and outputs
	rm -rf $(VENV) outputs
