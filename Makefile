# The README's two commands: `make demo` (main job on embedded defaults) and `make test`; `make docs`
# builds the site (docs/) into docs/_build/html with warnings as errors.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DOCS_STAMP := $(VENV)/.docs-installed

.PHONY: demo test test-slow docs lint bench venv clean

$(STAMP): setup.cfg pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: an unpinned torch requirement pulls a multi-GB CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test,sb3,minari,mujoco,pymunk,ray,video]'
	touch $(STAMP)

$(DOCS_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q -e '.[docs]'
	touch $(DOCS_STAMP)

venv: $(STAMP)

demo: $(STAMP)
	SDL_VIDEODRIVER=dummy $(BIN)/kcpo-gym demo

# -n auto --dist loadfile: one worker per core, each test file on one worker (its module
# fixtures built once); the suite builds the docs too, so it installs their extra. It runs the
# tests marked slow too (every published dataset verified, not only one per family: about 30 s
# more on 2 cores); test-slow runs only those.
test: $(DOCS_STAMP)
	$(BIN)/ruff check kcpo_gym tests benchmarks
	SDL_VIDEODRIVER=dummy $(BIN)/python -m pytest -q -n auto --dist loadfile --durations=15

test-slow: $(STAMP)
	SDL_VIDEODRIVER=dummy $(BIN)/python -m pytest -q -n auto --dist loadfile -m slow

# -E: a fresh environment every time (autodoc does not notice a changed docstring otherwise).
docs: $(DOCS_STAMP)
	$(BIN)/sphinx-build -W --keep-going -E -q -b html docs docs/_build/html
	@echo "docs: docs/_build/html/index.html"

bench: $(STAMP)
	$(BIN)/python benchmarks/env_step.py
	$(BIN)/python benchmarks/datasets.py --horizons 10 20
	$(BIN)/python benchmarks/engines.py
	$(BIN)/python benchmarks/control.py
	$(BIN)/python benchmarks/policies.py
	$(BIN)/python benchmarks/leaderboard.py
	SDL_VIDEODRIVER=dummy $(BIN)/python benchmarks/main_job.py

clean:
	rm -rf $(VENV) results docs/_build
