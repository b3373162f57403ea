# Two entry points, both self-contained on a fresh Linux machine with Python 3.11:
#   make hil    runs the quick HIL run against simulated devices and writes its report
#   make test   runs lint and the test suite
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
HIL_OUT ?= hil-results/latest

.PHONY: all venv hil test test-all lint bench clean

all: test

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[sim,train,test,cluster]'
	touch $(STAMP)

venv: $(STAMP)

hil: $(STAMP)
	$(BIN)/jetbridge hil run --out $(HIL_OUT)

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest -m "not slow"

test-all: lint
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) hil-results .pytest_cache .ruff_cache build *.egg-info
