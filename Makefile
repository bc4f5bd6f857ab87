# Everything runs from a virtual environment in the repository, built on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

# make demo: a test-unseen sequence streamed by an emulated CH110 through the daemon.
DEMO_BUILDING ?= B
DEMO_DURATION ?= 120
DEMO_SPEED ?= 4
DEMO_DIR ?= out/demo
DEMO_BUNDLE ?= models/default

# make deploy / rollback
BOARD ?=
SSH_PORT ?= 22
SSH_OPTS ?=
PREFIX ?= /opt/neurit
BUNDLE ?= models/default
CONFIG ?= deploy/edge.toml

# make bench: the step-latency cases use this trained TF-BRT's weights (default: fresh ones)
CHECKPOINT ?=

# make profile: neurit-edge profile on the board's current release, the report copied back
MODE ?= cpu
WINDOWS ?= 300
PACED_WINDOWS ?= 20
PROFILE_OUT ?=

# make bench-accuracy: every system trained for BENCH_BUDGET CPU-minutes (about 4 hours on 2 cores)
BENCH_BUDGET ?= 20

# make bench-real: a MoRPINet checkout (git clone https://github.com/ansfl/MoRPINet); every
# system trained for REAL_BUDGET CPU-minutes on its real robot (about 1 h 40 min on 2 cores)
MORPINET ?= ../MoRPINet
REAL_BUDGET ?= 8

.PHONY: setup system-deps test test-fast demo bench bench-accuracy bench-real bench-faults bench-board deploy rollback profile board board-stop clean

setup: $(STAMP)

# torch is pinned and installed first: any other torch request pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[edge,export,sim,bench,ros2,view,dev]'
	touch $(STAMP)

# The deploy tests talk to a real sshd on loopback and copy with rsync; the Zenoh
# security tests make their certificates with openssl.
system-deps:
	@if ! command -v rsync >/dev/null || ! [ -x /usr/sbin/sshd ] || ! command -v openssl >/dev/null; then \
		if [ "$$(id -u)" -eq 0 ]; then S=; else S="sudo -n"; fi; \
		$$S apt-get install -y -qq openssh-server rsync openssl >/dev/null || \
		{ $$S apt-get update -qq && $$S apt-get install -y -qq openssh-server rsync openssl >/dev/null; }; \
	fi

# The suite on TEST_JOBS workers, a test file to each at a time (its module fixtures built once).
TEST_JOBS ?= 2
test: setup system-deps
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile

# While working: everything but the slow and end-to-end tests, in about a minute.
test-fast: setup
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile -m "not slow and not e2e"

demo: setup
	$(PY) -m sim.cli sequence --building $(DEMO_BUILDING) --duration $(DEMO_DURATION) --seed 7 --out $(DEMO_DIR)/sequence --overwrite
	$(PY) -m edge.offline.demo --recording $(DEMO_DIR)/sequence --bundle $(DEMO_BUNDLE) --speed $(DEMO_SPEED) --work $(DEMO_DIR)

# The shipped model was trained on the bench preset with seed 0; bench-eval has the same
# training and validation sequences and test splits large enough to rank systems (20 and 30).
data/bench/dataset.json: | setup
	$(PY) -m sim.cli generate --preset bench --out data/bench --seed 0

data/bench-eval/dataset.json: | setup
	$(PY) -m sim.cli generate --preset bench-eval --out data/bench-eval --seed 0

bench: setup
	$(PY) -m benchmarks.decode_throughput
	$(PY) -m benchmarks.step_latency $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT))
	$(PY) -m benchmarks.orientation

bench-accuracy: setup data/bench-eval/dataset.json
	$(VENV)/bin/neurit-bench accuracy --data data/bench-eval --out benchmarks/results/accuracy --budget-min $(BENCH_BUDGET) --bundles $(BUNDLE)

bench-real: setup
	$(PY) -m benchmarks.real_orientation --morpinet $(MORPINET)
	$(PY) -m benchmarks.real_accuracy --morpinet $(MORPINET) --budget-min $(REAL_BUDGET) --bundles models/default-6axis

# The variables travel in the environment, never through a shell: a quote, a space or a
# semicolon in BOARD, SSH_OPTS or PREFIX is data that deploy/ship.py checks, not a command,
# and ssh options that run a local command (ProxyCommand, LocalCommand, ...) are refused.
# Every fault alone and together, disconnects, a silent device, a full disk (a tmpfs when
# run as root), an 8-hour soak at full speed and 1,000,000 decoder inputs: about 40 minutes.
bench-faults: setup
	$(PY) -m benchmarks.faults

deploy rollback profile: export NEURIT_BOARD = $(BOARD)
deploy rollback profile: export NEURIT_SSH_PORT = $(SSH_PORT)
deploy rollback profile: export NEURIT_SSH_OPTS = $(SSH_OPTS)
deploy rollback profile: export NEURIT_PREFIX = $(PREFIX)
deploy: export NEURIT_BUNDLE = $(BUNDLE)
deploy: export NEURIT_CONFIG = $(CONFIG)
profile: export NEURIT_MODE = $(MODE)
profile: export NEURIT_WINDOWS = $(WINDOWS)
profile: export NEURIT_PACED_WINDOWS = $(PACED_WINDOWS)
profile: export NEURIT_OUT = $(PROFILE_OUT)

deploy: setup
	$(PY) -m deploy.ship deploy --from-env

rollback: setup
	$(PY) -m deploy.ship rollback --from-env

profile: setup
	$(PY) -m deploy.ship profile --from-env

# make board: an emulated aarch64 board on this machine (deploy/board-in-a-box, docs/deploy.md),
# built once (about 10 minutes) and started; it prints the BOARD, SSH_PORT and SSH_OPTS for
# make deploy, rollback and profile. make board-stop halts it and undoes its mounts.
board:
	deploy/board-in-a-box build
	deploy/board-in-a-box start

board-stop:
	deploy/board-in-a-box stop

# make bench-board: all of it end to end on a 2-minute recording (benchmarks/board_in_a_box.py,
# about 50 minutes once the box is built); PYTHON310 (JetPack's Python) installs and profiles the wheel.
PYTHON310 ?=
bench-board: setup
	$(PY) -m benchmarks.board_in_a_box $(if $(PYTHON310),--python310 $(PYTHON310))

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache
