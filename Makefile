# Two set-up commands, both creating or reusing .venv:
#   make demo  - installs the core and runs the main job on the embedded default, writing under out/
#   make test  - installs the core with the test extras, lints and runs the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.core-installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e .
	touch $@

$(VENV)/.test-installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[test,ultralytics,ray]'
	touch $@ $(VENV)/.core-installed

demo: $(VENV)/.core-installed
	$(BIN)/sotif demo --out out/demo

# The linter first (its rules: [tool.ruff] in pyproject.toml), then the suite. pytest exits 5
# when it collected nothing; that is a broken suite here, not a pass.
test: $(VENV)/.test-installed
	$(BIN)/ruff check sotif tests
	@OMP_NUM_THREADS=2 $(BIN)/python -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: the suite is broken" >&2; exit 1; fi; exit $$rc

clean:
	rm -rf $(VENV) out
