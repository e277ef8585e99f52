# par4_ros: the two commands (make run, make test) set everything up on a fresh machine.
SHELL := /bin/bash
ENV := tools/run_in_env.sh
CYCLES ?= 10

.PHONY: setup run test bench clean

setup:
	@tools/setup.sh

run: setup
	@$(ENV) par4_sim --cycles $(CYCLES)

test: setup
	@$(ENV) python -m pytest test -q -p no:cacheprovider

bench: setup
	@$(ENV) par4_bench --output bench.json

clean:
	rm -rf build install log bench.json
