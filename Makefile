# Single entry point: `make test`, `make demo`, `make bench`. Each creates .venv when it is
# missing and installs the project into it once (again only when pyproject.toml changes).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -qq -e '.[test]'
	touch $(STAMP)

# one pytest worker per core and one more (a part of the suite waits on nodes that replay in
# realtime, whose cores another worker then uses), each test file on one worker (its module
# fixtures run once)
WORKERS := $(shell echo $$(( $$(nproc) + 1 )))
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -n $(WORKERS) --dist loadfile

demo: $(STAMP)
	$(PY) -m evaluation.demo

bench: $(STAMP)
	$(PY) bench/generate.py
	$(PY) bench/lidar.py
	$(PY) bench/detector.py
	$(PY) bench/stages.py
	$(PY) bench/transport.py
	$(PY) bench/replay.py
	$(PY) bench/bytes.py
	$(PY) bench/queries.py
	$(PY) bench/restart.py

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
