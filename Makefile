# par4_ros: the two commands (make run, make test) set everything up on a fresh machine.
SHELL := /bin/bash
ENV := tools/run_in_env.sh
CYCLES ?= 10
JOB ?= cycles
PICKS ?= 10

.PHONY: setup run test bench soak clean

setup:
	@tools/setup.sh

run: setup
	@$(ENV) par4_sim --job $(JOB) --cycles $(CYCLES) --picks $(PICKS)

test: setup
	@$(ENV) python -m pytest test -q -rsR -p no:cacheprovider

bench: setup
	@$(ENV) par4_bench --output bench.json

# Not in CI: Adept cycles for SOAK_MINUTES with every node's RSS and CPU sampled (tools/soak.py).
SOAK_MINUTES ?= 30
# SOAK_ARGS=--compare-unsplit: a second recorder without splitting beside the first
SOAK_ARGS ?=
soak: setup
	@$(ENV) python tools/soak.py --minutes $(SOAK_MINUTES) $(SOAK_ARGS)

clean:
	rm -rf build install log bench.json
