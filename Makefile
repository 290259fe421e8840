# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
CLI := $(VENV)/bin/dreamer-sac
DEMO_OUT ?= runs/demo
DEMO_MINUTES ?= 5

.PHONY: install test test-fast demo bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -e ".[dev]"
	touch $@

install: $(VENV)/.installed

## make test: the whole suite, real-simulator tests included (what CI runs)
test: install
	$(PY) -m pytest -q

## make test-fast: the quick loop: skips the tests that need the simulator or take long (markers
## `simulator`, `long`); metadrive cannot be imported in it, so an unmarked simulator test fails loudly
test-fast: install
	DREAMER_SAC_NO_SIMULATOR=1 $(PY) -m pytest -q -m "not simulator and not long"

## make demo: train the cpu preset briefly, evaluate on the test scenarios (driving GIF), render the world
## model's open-loop imagination (imagine_test.gif), write a report showing both
demo: install
	$(CLI) train --algo dreamer-sac --preset cpu --minutes $(DEMO_MINUTES) --out $(DEMO_OUT)/dreamer-sac --overwrite \
		--set train.final_eval_episodes=10
	$(CLI) eval $(DEMO_OUT)/dreamer-sac --scenarios test --episodes 10 --video
	$(CLI) imagine $(DEMO_OUT)/dreamer-sac --scenarios test --scenario 0 --context 5 --horizon 30
	$(CLI) report $(DEMO_OUT)
	@echo "Report: $(DEMO_OUT)/report.md"

bench: install
	PY=$(PY) bash benchmarks/run_all.sh

clean:
	rm -rf $(VENV) runs .pytest_cache
