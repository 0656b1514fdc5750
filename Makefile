# Two commands do all the set-up on a fresh machine (Python 3.11+, make, the package registries):
#   make demo   create .venv if missing, install pcaflow, run the main job on the built-in
#               simulated sequence and print where its outputs are
#   make test   create or update .venv with the test extras and run the whole test suite
#   make fuzz   the measured reliability campaign: FUZZ_MUTANTS mutants per input kind, each read in
#               its own forked process (kills, hangs, peak RSS counted), then FUZZ_KILLS SIGKILLs
#               of each writing command (one to two hours on 2 cores)
#   make docs   regenerate docs/results/{flow,vo,vo_heldout,real}.md and their figures (minutes)
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
DEMO_OUT ?= demo_out
FUZZ_MUTANTS ?= 1000
FUZZ_KILLS ?= 20
FUZZ_SEED ?= 1

.PHONY: demo test fuzz docs venv venv-test clean

$(BIN)/python:
	$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "pcaflow needs Python 3.11 or newer"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Reinstall whenever pyproject.toml changes.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@ $(VENV)/.installed

venv: $(VENV)/.installed
venv-test: $(VENV)/.installed-test

demo: venv
	$(BIN)/pcaflow demo $(DEMO_OUT)

test: venv-test
	$(BIN)/python -m pytest

fuzz: venv-test
	$(BIN)/python tests/test_fuzz.py --isolate --mutants $(FUZZ_MUTANTS) --seed $(FUZZ_SEED)
	$(BIN)/python tests/fuzz_kill.py --trials $(FUZZ_KILLS) --seed $(FUZZ_SEED)

# Regenerate the tracked results pages (minutes each); the commands alone write under out/.
docs: venv
	$(BIN)/pcaflow flow-eval --out docs/results/flow.md
	$(BIN)/pcaflow vo-eval --out docs/results/vo.md
	$(BIN)/pcaflow vo-eval --seeds 6 7 8 9 10 11 --scenes checkerboard --out docs/results/vo_heldout.md
	$(BIN)/pcaflow real-eval --out docs/results/real.md

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
