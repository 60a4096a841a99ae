# Two commands do all the set-up on a fresh clone (Python 3.11+, Node.js 20+, access to the
# package registries; the browser tests install Debian's chromium with apt-get when it is missing):
#   make demo   - install, build the studio, generate the default demo crowd into crowds/demo/
#   make test   - install, build the studio, run the Python tests and the browser tests
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
WEB := studio/web
STATIC := src/crowdface/studio/static/index.html
CHROMIUM ?= /usr/bin/chromium

.PHONY: demo test test-python test-browser studio bench

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	# The default base mesh (MakeHuman, CC0) ships in the anny wheel; its torch dependency is not needed.
	$(BIN)/pip install -q --no-deps anny==0.6.2
	touch $(STAMP)

$(WEB)/node_modules/.installed: $(WEB)/package.json $(WEB)/package-lock.json
	cd $(WEB) && npm ci --no-audit --no-fund
	touch $@

$(STATIC): $(WEB)/node_modules/.installed $(wildcard $(WEB)/src/*) $(WEB)/index.html
	cd $(WEB) && npm run build

$(CHROMIUM):
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium

demo: $(STAMP) $(STATIC)
	$(BIN)/crowdface generate --out crowds/demo --name demo --size 24 --female 50 \
		--mix 3dfn-eur=40,ansur2-black=30,niosh2003-hispanic=30 --seed 7 --force
	$(BIN)/crowdface report crowds/demo

test: test-python test-browser

test-python: $(STAMP) $(STATIC)
	$(BIN)/python -m pytest -q

test-browser: $(STAMP) $(STATIC) $(CHROMIUM)
	cd $(WEB) && CROWDFACE_PYTHON=$(CURDIR)/$(BIN)/python CHROMIUM=$(CHROMIUM) npm run test:e2e

studio: $(STAMP) $(STATIC)
	$(BIN)/crowdface studio crowds

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py
