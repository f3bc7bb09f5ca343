# The two commands of the README: `make demo` and `make test`. Everything else is a helper.
.PHONY: setup setup-train setup-test demo test lint clippy rust-test py-test bench baselines-test

PY := .venv/bin/python

setup:
	bash scripts/setup.sh

# The behaviour-policy training extra (torch + stable-baselines3).
setup-train:
	bash scripts/setup.sh --train

setup-test:
	bash scripts/setup.sh --test

# Starts the server with the shipped default model, runs a few stochastic-Hopper episodes from the
# Python client, prints score and latency, and stops the server.
demo: setup
	cargo build --release -p lmap-server --bin lmap-server
	$(PY) scripts/demo.py

# The tests install everything they exercise (torch, stable-baselines3 and Ray included): CI skips
# nothing that this machine kind can run.
test: setup-test lint rust-test py-test

lint:
	cargo fmt --all -- --check
	$(PY) -m ruff check client-py tests scripts baselines
	cd client-py && ../$(PY) -m mypy

# Clippy runs inside the test build: clippy-driver as the workspace crates' compiler lints them
# (the lints of `cargo clippy --all-targets -- -D warnings`) and compiles them, so the dependency
# graph is compiled once instead of once for clippy's check and once for the tests (6 minutes on
# this machine kind). CLIPPY_ARGS is how cargo-clippy itself hands its arguments to the driver.
CLIPPY_BUILD := RUSTC_WORKSPACE_WRAPPER="$$(rustc --print sysroot)/bin/clippy-driver" \
	CLIPPY_ARGS=-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__

rust-test:
	$(CLIPPY_BUILD) cargo test --workspace --all-targets --no-run
	$(CLIPPY_BUILD) cargo test --workspace

# Clippy alone (what rust-test also checks).
clippy:
	cargo clippy --all-targets -- -D warnings

# The Python suite and the end-to-end tests (they start the real server binary built above).
py-test:
	$(PY) -m pytest -q client-py/tests tests

# The d3rlpy baselines' own tests, in their own venv (python3 -m venv .venv-baselines &&
# .venv-baselines/bin/pip install -r baselines/requirements.txt); not part of `make test`.
baselines-test:
	.venv-baselines/bin/python -m pytest -q baselines/tests

bench:
	cargo bench -p lmap-models --bench models
	cargo run --release -p lmap-server --bin lmap-bench -- planner
