# Batch reduction of sky plates. `make demo` and `make test` set everything up.
SHELL := /bin/bash
PYTHON_BASE ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
CATALOG := catalogs/data/hip2.npz

export PYTHONDONTWRITEBYTECODE := 1
export MPLBACKEND := Agg

.PHONY: all venv catalog demo test bench clean reduce series simulate

all: demo

# The venv is rebuilt when missing, when its interpreter is gone, or when the pins changed.
$(STAMP): pyproject.toml constraints.txt
	@if [ ! -x $(PY) ] || ! $(PY) -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null; then \
	  rm -rf $(VENV) && $(PYTHON_BASE) -m venv $(VENV); fi
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	@touch $@

venv: $(STAMP)

$(CATALOG): $(STAMP) catalogs/*.py
	$(PY) -m pipeline catalog build --out $@

catalog: $(CATALOG)

test: $(STAMP) $(CATALOG)
	$(PY) -m pytest -n 2 tests

clean:
	rm -rf build out data/demo *.egg-info
