# The two commands of the README. Both create (and then reuse) .venv in the
# repository, installing the CPU build of torch first when torch is missing,
# so pip never pulls a multi-GB CUDA build by accident.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# On machines without a local torch wheel, point pip at PyTorch's CPU wheel
# index, e.g. make TORCH_PIP_ARGS="--index-url <PyTorch CPU index URL>" demo
TORCH_SPEC ?= torch==2.13.0
TORCH_PIP_ARGS ?=

.PHONY: demo test bench setup clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet $(TORCH_PIP_ARGS) "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

setup: $(VENV)/.installed

# The main job. First a trained agent, in seconds: the shipped pretrained UCAP agent's success on 8 test
# episodes of each of the 8 agents, and one of its episodes as a GIF. Then the whole Table 1 pipeline at demo
# scale (about 5 minutes on 2 CPU cores), its table printed at the end.
demo: $(VENV)/.installed
	$(VENV)/bin/ucap evaluate --level goto-distractor --planner pretrained:goto-distractor --episodes 8 --quiet
	$(VENV)/bin/ucap render --level goto-distractor --planner pretrained:goto-distractor --agent standard \
		--out results/pretrained-standard.gif --force
	$(VENV)/bin/ucap reproduce table1 --level goto-distractor --preset demo --workers 2 --out results/demo

# Tests in parallel (pytest-xdist): the tests that share a module's fixture run on one worker (conftest.py).
TEST_WORKERS ?= auto
test: $(VENV)/.installed
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=15

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_env_expert.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
