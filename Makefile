# The README's two commands, and the pieces they are made of.
CARGO ?= cargo
ASSETS ?= assets
GGUF := $(ASSETS)/smollm2/SmolLM2-135M-Instruct.Q4_1.gguf

.PHONY: demo test assets build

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
