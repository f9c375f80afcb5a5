# The two commands of the README: `make run` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
PIP_VERSION := 26.3.1

.PHONY: run test test-slow test-all lint typecheck bench readme-figures lock clean

# Every install takes the exact versions of requirements.lock.
$(STAMP): pyproject.toml requirements.lock
	$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "bbw needs Python >= 3.11"'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet pip==$(PIP_VERSION)
	$(BIN)/python -m pip install --quiet -c requirements.lock -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/bbw serve --demo --data-dir data

lint: $(STAMP)
	$(BIN)/ruff check .
	$(MAKE) --no-print-directory typecheck

# mypy reads the packages by their installed names (bbw.core, ...): build/typecheck/bbw
# links the three folders, since mypy does not follow the editable install's import hook.
typecheck: $(STAMP)
	mkdir -p build/typecheck/bbw
	for p in core sessions server; do ln -sfn ../../../$$p build/typecheck/bbw/$$p; done
	$(BIN)/mypy

# The quick suite (under 5 minutes on 2 cores): everything not marked slow.
test: lint
	$(BIN)/python -m pytest -q -m "not slow"

# The slow tests alone: soak, schemathesis, fuzzing, the browser, the crash and Dask runs.
test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow --durations=12

# What CI runs: the quick suite, then the slow one.
test-all: test test-slow

bench: $(STAMP)
	$(BIN)/python bench/kernel.py
	$(BIN)/python bench/memory.py

# Rerun the commands behind the README's measured tables and rewrite them between their
# markers; `bbw readme-figures --check` only reports what drifted.
readme-figures: $(STAMP)
	$(BIN)/bbw readme-figures --readme README.md

# Re-resolve pyproject.toml's ranges in a scratch venv and write the result to requirements.lock.
lock:
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet pip==$(PIP_VERSION)
	.lock-venv/bin/python -m pip install --quiet '.[test]'
	{ sed -n '1,2p' requirements.lock; .lock-venv/bin/python -m pip freeze --exclude-editable \
	  | grep -v '^bbw'; } > requirements.lock.new
	mv requirements.lock.new requirements.lock
	rm -rf .lock-venv

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache
