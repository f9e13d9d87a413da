# MLDT kit. Every target sets itself up: on a fresh clone, `make test` and `make reproduce` need only
# Python >= 3.10, a C/C++ compiler and CMake (llama-cpp-python is built from source, ~6 minutes once).

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# Portable llama.cpp build: the default native build crashes on AVX-512/AMX Xeons. Override on other CPUs,
# e.g. `make test LLAMA_CMAKE_ARGS="-DGGML_NATIVE=ON"` (Apple Silicon) or
# `LLAMA_CMAKE_ARGS="-DGGML_NATIVE=OFF -DGGML_AVX2=OFF -DGGML_FMA=OFF -DGGML_F16C=OFF -DGGML_BMI2=OFF -DLLAVA_BUILD=OFF"` (no AVX2).
# LLAVA_BUILD=OFF skips llama-cpp-python's multimodal library (mtmd), which the kit never loads.
LLAMA_CMAKE_ARGS ?= -DGGML_NATIVE=OFF -DGGML_AVX2=ON -DGGML_FMA=ON -DGGML_F16C=ON -DGGML_BMI2=ON -DLLAVA_BUILD=OFF
PYTEST_ARGS ?=
# pytest-xdist workers for `make test` and `make test-fast`: auto is one per CPU.
PYTEST_WORKERS ?= auto
# The model `make model` fetches (fetch.py MODELS): smollm2-135m, or gemma3-270m (Gemma Terms of Use).
MODEL ?= smollm2-135m

.PHONY: all venv install model default-model peers test test-fast test-train reproduce data bench finetune clean

all: test

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

venv: $(PY)

# The stamp records that the kit and its [dev] extra are installed; it is redone when pyproject.toml changes.
$(VENV)/.installed-dev: pyproject.toml | $(PY)
	CMAKE_ARGS="$(LLAMA_CMAKE_ARGS)" $(PY) -m pip install --quiet -e '.[dev]'
	touch $@

install: $(VENV)/.installed-dev

model: | $(PY)
	$(PY) fetch.py $(MODEL)

# test and reproduce always take the default model, whatever MODEL says (the shell may set one)
default-model: | $(PY)
	$(PY) fetch.py smollm2-135m

# VirtualHome's executor and EAI's programs (MIT wheels, no dependencies), sha256-checked, cached in
# .peers/ for tests/test_vh_peers.py and bench/vh_agreement.py; offline, it warns and those tests skip.
peers: | $(PY)
	$(PY) bench/vh_peers.py fetch

# The whole suite, on every CPU: pytest-xdist hands out whole modules, the slow ones first
# (tests/conftest.py). PYTEST_WORKERS=0 runs it in this process.
test: install default-model peers
	$(PY) -m pytest -n $(PYTEST_WORKERS) --dist loadscope --no-loadscope-reorder $(PYTEST_ARGS)

# The fast tier: no model, no network, no whole pipeline or shipped row (deselects model, peers, e2e).
test-fast: install
	MLDT_TEST_FAST=1 $(PY) -m pytest -n $(PYTEST_WORKERS) --dist worksteal -m "not model and not peers and not e2e" $(PYTEST_ARGS)

reproduce: install default-model
	$(VENV)/bin/mldt reproduce $(if $(LIVE),--live --ship --model $(MODEL) $(if $(DATASETS),--datasets $(DATASETS),),) $(if $(LIMIT),--limit $(LIMIT),) $(if $(ROWS),--rows $(ROWS),) $(if $(METHODS),--methods $(METHODS),) $(if $(PARALLEL),--parallel $(PARALLEL),) $(if $(SHARD),--shard $(SHARD),)

# Regenerate data/ (scenes, tasks, manifest) byte for byte from the generator's seeds, then the
# demo pools that are rendered from the training split.
data: install
	$(VENV)/bin/mldt data
	$(VENV)/bin/mldt demos

# Benchmarks write their figures to results/bench/*.json.
bench: install model
	@set -e; for script in bench/bench_*.py; do echo "== $$script"; $(PY) $$script; done

# The [train] extra (torch 2.13.0 CPU, transformers, peft, gguf, safetensors), only for fine-tuning.
# TORCH_INDEX, e.g. "--index-url URL" of PyTorch's CPU-only wheels, installs torch from there first
# (a plain pip install of torch on Linux pulls a multi-GB CUDA build).
TORCH_INDEX ?=
$(VENV)/.installed-train: pyproject.toml | $(PY)
	$(if $(TORCH_INDEX),$(PY) -m pip install --quiet torch==2.13.0 $(TORCH_INDEX),)
	$(PY) -m pip install --quiet -e '.[train]'
	touch $@

# The fine-tuning tests with the [train] extra installed (`make test` skips those that need torch).
test-train: install $(VENV)/.installed-train model
	$(PY) -m pytest tests/test_tune.py tests/test_tune_train.py $(PYTEST_ARGS)

# Rebuild the corpora and the LoRA adapters (hours on 2 CPU cores). Running it again resumes an
# interrupted rebuild from its checkpoints in results/tune, and re-exports a finished one from its
# last checkpoint; a run whose corpus or settings changed is refused there. FRESH=1 discards the
# checkpoints and trains every adapter from the first step.
finetune: install $(VENV)/.installed-train model
	$(VENV)/bin/mldt corpus --method all --teacher oracle
	$(VENV)/bin/mldt tune --method all $(if $(filter 1,$(FRESH)),--fresh,)

clean:
	rm -rf $(VENV) models build *.egg-info .pytest_cache .hypothesis results/runs results/tmp results/cache results/tune \
		results/report data/corpus .peers
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
