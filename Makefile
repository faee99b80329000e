# flexinv: `make demo` and `make test` are the two commands a newcomer types.
# Every target depends on the virtual environment, which is built from the project's
# own files (pyproject.toml, requirements-lock.txt) when it is missing or stale.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: demo test test-all bench reliability lint clean

$(VENV): pyproject.toml requirements-lock.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-lock.txt
	$(PY) -m pip install --quiet --no-deps -e '.[dev]'
	touch $(VENV)

demo: $(VENV)
	$(VENV)/bin/flexinv demo

test: $(VENV)
	$(PY) -m pytest -q

test-all: $(VENV)
	$(PY) -m pytest -q -m ''

bench: $(VENV)
	$(PY) benchmarks/run_all.py

reliability: $(VENV)
	$(PY) benchmarks/reliability.py

lint: $(VENV)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis out
