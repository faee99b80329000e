# flexinv: `make demo` and `make test` are the two commands a newcomer types (`make help`).
# Every target depends on the virtual environment, which is built from the project's
# own files (pyproject.toml, requirements-lock.txt) when it is missing or stale; the
# install is quiet, and its log is shown only when it fails.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: help demo test test-all bench reliability lint image-check clean browser

help:  ## this list
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/^([a-z-]+):.*## /  make \1\t/' | expand -t 22

$(VENV): pyproject.toml requirements-lock.txt
	@echo "setting up $(VENV) (first run only; log in $(VENV).log)" >&2
	@{ $(PYTHON) -m venv $(VENV) \
	   && $(PY) -m pip install --quiet --upgrade pip \
	   && $(PY) -m pip install --quiet -r requirements-lock.txt \
	   && $(PY) -m pip install --quiet --no-deps -e '.[dev]'; } > $(VENV).log 2>&1 \
	 || { cat $(VENV).log >&2; echo "installing $(VENV) failed (log above)" >&2; exit 1; }
	@touch $(VENV)

demo: $(VENV)  ## set up, then run the main job end to end (a few minutes the first time)
	$(VENV)/bin/flexinv demo

# the results page's browser test drives Debian's chromium: installed here where apt-get
# runs as root and it is missing; elsewhere that one test is skipped, saying why
browser:
	@if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then \
	  if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	    echo "installing chromium for the browser test (log in .browser.log)" >&2; \
	    { apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y \
	        chromium chromium-driver; } > .browser.log 2>&1 \
	    || { cat .browser.log >&2; echo "chromium not installed: the browser test is skipped" >&2; }; \
	  else echo "no chromium here (and no apt-get as root): the browser test is skipped" >&2; fi; \
	fi

test: $(VENV) browser  ## the default test suite (slow cases excluded)
	$(PY) -m pytest -q --durations=40

test-all: $(VENV) browser  ## every test, the slow cases included
	$(PY) -m pytest -q -m ''

bench: $(VENV)  ## the benchmarks, written to benchmarks/RESULTS.md (run on a quiet machine)
	$(PY) benchmarks/run_all.py

reliability: $(VENV)  ## the reliability suite at full scale, written to RELIABILITY.md
	$(PY) benchmarks/reliability.py

image-check: $(VENV)  ## build the runtime image with podman, run both roles, check a result
	$(PY) docker/image_check.py

lint: $(VENV)  ## ruff
	$(VENV)/bin/ruff check .

clean:  ## remove the virtual environment and build output
	rm -rf $(VENV) $(VENV).log .browser.log build *.egg-info .pytest_cache .hypothesis out
