# `make demo` and `make test` each set up .venv (package + dependencies from PyPI) when missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: setup demo test bench viewer-check clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/agbr demo --out out

test: $(STAMP)
	$(VENV)/bin/ruff check agbr_rerun tests bench tools
	$(VENV)/bin/ruff format --check agbr_rerun tests bench tools
	env -u RERUN PATH="$(CURDIR)/$(VENV)/bin:$$PATH" $(PY) -m pytest -n 2 --durations=15

bench: $(STAMP)
	env -u RERUN PATH="$(CURDIR)/$(VENV)/bin:$$PATH" $(PY) bench/run.py

# the recordings in the real Rerun web viewer (headless Chromium, installed from Debian when missing): a
# screenshot per tab in out/viewer/, fails when a view is empty; slow (minutes), so not part of `make test`
viewer-check: $(STAMP)
	command -v chromium >/dev/null 2>&1 || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium)
	env -u RERUN PATH="$(CURDIR)/$(VENV)/bin:$$PATH" $(PY) tools/viewer_check.py --out out/viewer

clean:
	rm -rf out .pytest_cache build *.egg-info
