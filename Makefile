# Two commands on a fresh clone:  `make demo`  and  `make test`.  Both set up .venv first.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin

.PHONY: setup demo demo-headless test test-busy lowest bench bundle clean

$(BIN)/.installed: pyproject.toml setup.py backend_sim/_rodkernel.c backend_sim/_dynkernel.c backend_sim/_camkernel.c backend_sim/_buffers.h Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,packaging]'  # packaging: the frozen-bundle test builds one
	touch $@

setup: $(BIN)/.installed

$(BIN)/.installed-bench: $(BIN)/.installed   # the bench extra (PyElastica baseline) on top
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	touch $@

demo: setup            ## the console with the bundled simulator (needs a display)
	$(BIN)/bronchoconsole demo

demo-headless: setup   ## the scripted touch tour offscreen; screenshots + report in tour-out/
	$(BIN)/bronchoconsole demo --headless --out tour-out

test:                  ## unit, ui (offscreen) and system (real simulator over zenoh) tests
	@sh tests/system_packages.sh
	@$(MAKE) --no-print-directory setup
	$(BIN)/python -m pytest

test-busy:             ## the same tests beside 2 CPU burners (a busy laptop, a shared runner)
	@sh tests/system_packages.sh
	@$(MAKE) --no-print-directory setup
	$(BIN)/python -m tests.busy

# The lowest versions pyproject.toml allows (each direct dependency at its floor, what they pull in
# at its newest), in a scratch venv outside the repo; the unit tests against them. Not part of `test`.
LOWEST ?= /tmp/bronchoconsole-lowest
lowest:                ## unit tests on the lowest allowed versions (scratch venv in $(LOWEST); PYTHON=python3.11 for the lowest Python)
	rm -rf $(LOWEST)
	$(PYTHON) -m venv $(LOWEST)
	$(LOWEST)/bin/python -m pip install --quiet uv
	$(LOWEST)/bin/uv pip install --python $(LOWEST)/bin/python --resolution lowest-direct -e '.[test]'
	$(LOWEST)/bin/uv pip list --python $(LOWEST)/bin/python
	$(LOWEST)/bin/python -m pytest tests/unit

bench: $(BIN)/.installed-bench  ## latency, jitter, CPU and mechanics figures as JSON (installs '.[bench]')
	$(BIN)/bronchoconsole bench

bundle: setup          ## PyInstaller one-folder app in dist/BronchoConsole/ and its archive; prints sizes, start-up time, self-test
	$(BIN)/python packaging/build.py --self-test --archive

clean:
	rm -rf $(VENV) tour-out build dist *.egg-info
