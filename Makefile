# bpp3d — `make demo` and `make test` work on a fresh clone (they create .venv).
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | cksum | cut -d' ' -f1)

.PHONY: demo test install bench docs clean wheel-test

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -c constraints.txt -e ".[test,physics,train]"
	@$(PY) -c "import torch, sys; v = torch.__version__; sys.exit(0 if v.startswith('2.13.0') and '+cu' not in v else 'wrong torch ' + v)"
	@rm -f $(VENV)/.installed-*
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/bpp3d demo

test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadfile tests

# the built wheel, installed with its extras into a fresh venv: the CLI from site-packages,
# the pretrained models and the app's files inside it, and a cold server's first plans
WHEEL_VENV := .wheel-venv
wheel-test: $(STAMP)
	rm -rf dist $(WHEEL_VENV)
	$(PY) -m build --wheel --outdir dist . >/dev/null
	$(PYTHON) -m venv $(WHEEL_VENV) || python3 -m venv $(WHEEL_VENV)
	$(WHEEL_VENV)/bin/pip install -q --upgrade pip
	$(WHEEL_VENV)/bin/pip install -q -c constraints.txt "$$(ls dist/bpp3d-*.whl)[train,app,physics]"
	cd $$(mktemp -d) && $(CURDIR)/$(WHEEL_VENV)/bin/python -c "import bpp3d, pathlib; \
		p = pathlib.Path(bpp3d.__file__).parent; assert 'site-packages' in str(p), p; \
		assert (p / 'models' / 'rs-10.pt').is_file() and (p / 'app' / 'static' / 'play.html').is_file()"
	cd $$(mktemp -d) && $(CURDIR)/$(WHEEL_VENV)/bin/python $(CURDIR)/scripts/first_plan.py \
		--bpp3d $(CURDIR)/$(WHEEL_VENV)/bin/bpp3d
	cd $$(mktemp -d) && $(CURDIR)/$(WHEEL_VENV)/bin/bpp3d evaluate --policy pretrained:rs-10 --episodes 2

bench: $(STAMP)
	$(VENV)/bin/bpp3d bench

docs: $(STAMP)
	$(VENV)/bin/mkdocs build --strict -d site

clean:
	rm -rf $(VENV) $(WHEEL_VENV) build dist site *.egg-info src/*.egg-info .pytest_cache
