# gravnav: the two commands.  `make bench` and `make test` each create .venv if needed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
# every package pinned (numpy, scipy, pyproj, ... and what they pull in), so that a fresh
# clone reproduces the README's figures to the metre on x86-64 Linux; refresh with
# `.venv/bin/pip freeze --exclude-editable > constraints.txt` after changing pyproject.toml
CONSTRAINTS := constraints.txt

.PHONY: bench test bench-perf data bytecode clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml $(CONSTRAINTS) | $(BIN)/python
	$(BIN)/python -m pip install --quiet -c $(CONSTRAINTS) -e '.[plot]'
	touch $@

$(TEST_STAMP): pyproject.toml $(CONSTRAINTS) | $(BIN)/python
	$(BIN)/python -m pip install --quiet -c $(CONSTRAINTS) -e '.[test,plot]'
	touch $@ $(STAMP)

# the public data files the data path lacks (none when ../shared/data is there), verified, into the user cache
data: $(STAMP)
	$(BIN)/gravnav data fetch --quiet

# the project's bytecode, compiled once (incremental: only changed modules): an editable install gets none,
# and with PYTHONDONTWRITEBYTECODE set every process of the bench would compile every module again
# (measured: 0.3-0.4 s of CPU per process, thirteen processes)
bytecode: $(STAMP)
	$(BIN)/python -m compileall -q -j 0 gravnav messages services benchmarks > /dev/null

bench: $(STAMP) data bytecode
	$(BIN)/gravnav bench

test: $(TEST_STAMP) data bytecode
	$(BIN)/python -m pytest -q

bench-perf: $(TEST_STAMP) bytecode
	$(BIN)/python -m benchmarks.run_all

clean:
	rm -rf $(VENV) runs .pytest_cache
