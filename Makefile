# df3 — make help lists the targets.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: help install test demo tables lint clean gpu-check gpu-wheels

help:  ## list targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'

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

tables: $(STAMP)  ## the paper's Tables II and III on the embedded default (15 stage-2 runs in two one-thread lanes)
	BIN=$(BIN) bash experiments/tables.sh

lint: $(STAMP)  ## ruff
	$(BIN)/ruff check src tests

# On a GPU node (docs/benchmarks.md, "GPU check"): df3 installed with --no-deps beside the node's own torch; the
# venv's python where there is one, else $(PY). CHECK_ARGS: e.g. --steps 20 --sections bench,train
CHECK_PY := $(if $(wildcard $(BIN)/python),$(BIN)/python,$(PY))
gpu-check:  ## on one CUDA GPU: CUDA tests, bench fp32 + bf16, 50 training steps, ONNX (outputs/gpu_check)
	$(CHECK_PY) -m df3.cli.check $(CHECK_ARGS)

# The pure-Python packages a GPU node's software may lack, at the versions df3 is tested with; pip wheel, because
# antlr4-python3-runtime 4.9.3 is published as a source archive only (built here into a py3-none-any wheel)
GPU_WHEELS := hydra-core==1.3.8 omegaconf==2.3.1 antlr4-python3-runtime==4.9.3
gpu-wheels:  ## wheels/ of hydra-core, omegaconf, antlr4 for a GPU node without them (needs the package index)
	$(CHECK_PY) -m pip wheel --no-deps -w wheels $(GPU_WHEELS)

clean:  ## remove the venv and outputs
	rm -rf $(VENV) outputs
