# The README's two commands, and the pieces they are made of.
CARGO ?= cargo
ASSETS ?= assets
GGUF := $(ASSETS)/smollm2/SmolLM2-135M-Instruct.Q4_1.gguf

.PHONY: demo test assets build bench

## Fetch assets, build in release, run the main job on the default model.
demo: assets build
	target/release/nesypr inspect $(GGUF)

## Fetch assets and run the whole test suite.
test: assets
	$(CARGO) test --release

assets:
	tools/setup --assets $(ASSETS)

build:
	$(CARGO) build --release

## Per-plan bench on this CPU (a sample: bench/README.md), the backbone beside llama.cpp,
## then bench/results/plan.md + plan.svg from every recorded per-plan run.
bench: assets
	$(CARGO) bench --bench plan -- --device cpu --every 9 --out bench/results/plan-cpu-$$(date -u +%Y-%m-%dT%H%MZ).json
	bench/backbone/run
	$(CARGO) bench --bench plan -- --render bench/results/plan-*.json
