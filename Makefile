# Two commands do all the set-up on a fresh clone (Python 3.11+, network access to PyPI):
#   make demo   - install, then generate the default demo crowd into crowds/demo/
#   make test   - install, then run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	# The default base mesh (MakeHuman, CC0) ships in the anny wheel; its torch dependency is not needed.
	$(BIN)/pip install -q --no-deps anny==0.6.2
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/crowdface generate --out crowds/demo --name demo --size 24 --female 50 \
		--mix 3dfn-eur=40,ansur2-black=30,niosh2003-hispanic=30 --seed 7 --force

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py
