# Two entry points, both self-contained on a fresh Linux machine with Python 3.11:
#   make hil    runs the quick HIL run against simulated devices and writes its report
#               (installs only what that run needs: the project with its sim extra)
#   make test   runs lint and the test suite (installs the full set: sim, train, test, cluster)
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
HIL_STAMP := $(VENV)/.installed-hil-stamp
HIL_OUT ?= hil-results/latest

.PHONY: all venv hil test test-all lint bench clean

all: test

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Everything lint and the tests need (torch CPU build, Dask, the test tools). It includes the
# sim extra, so it stands for the HIL set too.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[sim,train,test,cluster]'
	touch $(STAMP) $(HIL_STAMP)

# What the HIL run needs: the simulators and the harness (the sim extra), no torch, no Dask.
$(HIL_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[sim]'
	touch $(HIL_STAMP)

venv: $(STAMP)

hil: $(HIL_STAMP)
	$(BIN)/jetbridge hil run --out $(HIL_OUT)

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest -m "not slow" --durations=15

test-all: lint
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) hil-results .pytest_cache .ruff_cache build *.egg-info
