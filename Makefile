# The README's two commands, and the pieces they are made of.
CARGO ?= cargo
ASSETS ?= assets
GGUF := $(ASSETS)/smollm2/SmolLM2-135M-Instruct.Q4_1.gguf
BUNDLE ?= models/minecraft
DEMO_DOMAIN := $(ASSETS)/pddlgym/minecraft.pddl
DEMO_PROBLEM ?= $(ASSETS)/pddlgym/minecraft_test/test_problem0.pddl

.PHONY: demo test assets build bench ipc-venv

## Fetch assets, build in release, run the main job on the default model: a whole plan
## for a PDDLGym minecraft test problem in one inference, with contrastive planning.
demo: assets build
	target/release/nesypr plan --bundle $(BUNDLE) $(DEMO_DOMAIN) $(DEMO_PROBLEM)

## Fetch assets and run the whole test suite.
test: assets ipc-venv
	$(CARGO) test --release

assets:
	tools/setup --assets $(ASSETS)

build:
	$(CARGO) build --release

## The Python client's venv (PyPI iceoryx2, the crate's version) that tests/ipc_python.rs
## runs tools/nesypr_client.py in; the stamp is written only once the install succeeded.
IPC_VENV := target/ipc-venv
ipc-venv: $(IPC_VENV)/.installed
$(IPC_VENV)/.installed:
	python3 -m venv --clear $(IPC_VENV)
	$(IPC_VENV)/bin/python -m pip install --quiet --disable-pip-version-check iceoryx2==0.10.0
	touch $@

## Per-plan bench on this CPU (a sample of each suite with its bundle: bench/README.md), the backbone beside llama.cpp,
## then bench/results/plan.md + plan.svg from every recorded per-plan run.
bench: assets
	for s in minecraft rearrangement glibrearrangement virtualhome; do \
	  t=1024; [ $$s = virtualhome ] && t=3072; \
	  $(CARGO) bench --bench device -- --device cpu --every 9 --suites $$s --bundle models/$$s \
	    --max-task-tokens $$t --out bench/results/plan-cpu-$$s-$$(date -u +%Y-%m-%dT%H%MZ).json || exit 1; \
	done
	bench/backbone/run
	$(CARGO) bench --bench device -- --render bench/results/plan-*.json
