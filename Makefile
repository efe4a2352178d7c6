# The two commands a newcomer types (README): `make demo` runs the main job, `make test` the tests.
# Both create the virtual environment .venv on first use (from pyproject.toml only).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export RERUN_ANALYTICS ?= false
export OMP_NUM_THREADS ?= 2

.PHONY: venv demo demo-train demo-policy test test-fast reliability clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e '.[all,dev]'
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

# The main job: serve the bundled dexart-bucket checkpoint over Zenoh on loopback, run a client on
# dexart-bucket against it with a Rerun recording, analyse the recording (scripts/demo.sh).
demo: $(STAMP)
	BIN=$(BIN) ./scripts/demo.sh

# The whole path from nothing: collect a few dexart-bucket demos, train `tiny`, serve it, run a
# client on dexart-bucket (scripts/demo_train.sh).
demo-train: $(STAMP)
	BIN=$(BIN) ./scripts/demo_train.sh

# The model alone: synthetic demos, train `tiny`, one chunk at NFE 1 with its v_inv / v_var energies.
demo-policy: $(STAMP)
	$(BIN)/python -m koopmanflow.policy.demo --out runs/demo-policy

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=15

# The inner loop: everything but the slow tests (real processes, MuJoCo episodes, training; tests/conftest.py)
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" --durations=5

# The reliability suite against real processes on loopback (tests/reliability/; each script runs alone too,
# with its own flags): 100k fuzzed requests to kf-serve, a replica killed under load behind kf-router,
# an idle link and a dead server. Writes results/reliability/{fuzz,soak,keepalive}.json (about 25 min).
reliability: $(STAMP)
	$(BIN)/python -m tests.reliability.fuzz
	$(BIN)/python -m tests.reliability.soak
	$(BIN)/python -m tests.reliability.keepalive

clean:
	rm -rf $(VENV) runs
