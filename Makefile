# Two commands do all the set-up on a fresh machine:
#   make demo   builds the environment, then runs the demo on the embedded procedural objects
#   make test   builds the environment, then runs the linter (ruff) and the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
TORCH_PINS ?= torch==2.14.1 torchvision==0.29.1
PYTEST_ARGS ?=
DEMO_ARGS ?=
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: all venv gl test demo clean

all: test

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install $(TORCH_PINS)
	$(PY) -m pip install -e '.[test,pretrained,plot]'
	touch $(STAMP)

venv: $(STAMP)

gl:
	@bash scripts/ensure_gl.sh

test: $(STAMP) gl
	$(VENV)/bin/ruff check .
	$(PY) -m pytest $(PYTEST_ARGS)

demo: $(STAMP) gl
	$(PY) scripts/demo.py $(DEMO_ARGS)

clean:
	rm -rf $(VENV) outputs
