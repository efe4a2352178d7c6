# The two commands a newcomer types (README): `make demo` runs the main job, `make test` the tests.
# Both create the virtual environment .venv on first use (from pyproject.toml only).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export RERUN_ANALYTICS ?= false
export OMP_NUM_THREADS ?= 2

.PHONY: venv demo test bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[all,dev]'
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

# The main job, as far as it is built: make a small synthetic demo set, train `tiny`
# on it and sample a chunk at NFE 1, printing the v_inv / v_var energies.
demo: $(STAMP)
	$(BIN)/python -m koopmanflow.policy.demo --out runs/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) runs
