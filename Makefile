# agloc — the two commands a fresh machine needs: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
AGLOC  := $(VENV)/bin/agloc
DEMO   := .demo

.PHONY: venv install test lint demo serve container-test clean openapi

$(VENV)/.installed: pyproject.toml constraints-cpu.txt
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -c constraints-cpu.txt -e '.[test]'
	touch $@

venv install: $(VENV)/.installed

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

test: $(VENV)/.installed
	$(PY) tools/fetch_test_data.py
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest

demo: $(VENV)/.installed
	$(PY) tools/demo.py --workdir $(DEMO)

serve: $(VENV)/.installed
	$(AGLOC) serve $(DEMO)/store --host 127.0.0.1 --port 8000

openapi: $(VENV)/.installed
	$(AGLOC) openapi --out openapi/openapi.json

clean:
	rm -rf $(DEMO) .cache .pytest_cache .ruff_cache

container-test: $(VENV)/.installed
	bash tools/container_test.sh
