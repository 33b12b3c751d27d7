# kinlearn: the two entry points are `make demo` (main job) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.kinlearn-installed
DEMO_DIR ?= runs/demo
export MUJOCO_GL ?= egl
# Every editable install of a project with a package-dir mapping (kinlearn.robots = robots/,
# ...) ends in setuptools' note "Editable installation. Please be careful with folders in
# your working directory ..." (InformationOnly, not a problem: the data is declared, see
# pyproject). It is the only text `make setup` would print; hidden by its exact message.
EDITABLE_ENV := PYTHONWARNINGS="ignore:Editable installation"

.PHONY: setup system-deps demo test lint format bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip "setuptools>=77" wheel
	# torch pinned here: a looser requirement with no torch installed pulls a multi-GB CUDA build.
	$(BIN)/pip install --quiet torch==2.13.0
	$(EDITABLE_ENV) $(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

system-deps:
	bash tools/install_system_deps.sh

# Main job on the embedded default robot (simulated iiwa14): collect -> fit -> execute.
demo: setup
	bash tools/demo.sh $(DEMO_DIR)

test: setup system-deps
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	# two workers for the compute tests, then the wall-clock ones alone (tests/conftest.py)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m 'not realtime'
	$(BIN)/python -m pytest -q -m realtime

lint: setup
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

clean:
	rm -rf $(VENV) build dist *.egg-info runs
