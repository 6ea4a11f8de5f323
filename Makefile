# The two commands of the README. Both create .venv and install the project on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: run test test-compose figures clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@touch $(STAMP)

# The main job: the paper's offline-vs-online comparison as real processes over Zenoh.
run: $(STAMP)
	@$(BIN)/skytow run

# The test suite (starts every process it needs itself).
test: $(STAMP)
	@$(BIN)/python -m pytest

# docker compose for real (README, "Docker compose"): starts dockerd if none runs, pulls the
# base images or builds stand-ins, runs the README's compose commands and checks them.
test-compose: $(STAMP)
	@SKYTOW_COMPOSE_ENGINE=1 $(BIN)/python -m pytest -p no:cacheprovider -rs -s tests/test_compose_engine.py

# The paper's Fig. 4 and Fig. 5 as PNG in runs/figures/.
figures: $(STAMP)
	$(BIN)/skytow figures --out runs/figures

clean:
	rm -rf $(VENV) runs .pytest_cache
