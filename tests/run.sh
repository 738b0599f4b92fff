#!/usr/bin/env bash
# The project's test command (README.md), complete on a fresh machine with Rust and
# Python 3: it installs cargo-nextest when missing and (re)makes the Python client's venv
# (.venv) when missing or stale, then checks the formatting, builds every binary in
# release (the tests run them), runs every Rust test with nextest, and last the Python
# client's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
export MATMUL_NUM_THREADS=1

if ! cargo nextest --version >/dev/null 2>&1; then
  echo "== cargo-nextest missing: installing it"
  cargo install --locked cargo-nextest
fi

# The venv is stale when its Python does not run, when it lacks the client or pytest, or
# when client/python/pyproject.toml changed since it was installed (a copy is kept in it).
# The client is installed editable, so changes to its sources need no reinstall.
stamp=.venv/foresight-pyproject.toml
if ! .venv/bin/python -c 'import foresight_client, pytest' >/dev/null 2>&1 ||
  ! cmp -s client/python/pyproject.toml "$stamp"; then
  echo "== python venv for the Python client (.venv)"
  if ! .venv/bin/python -c '' >/dev/null 2>&1; then
    python3 -m venv --clear .venv
  fi
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e 'client/python[test]'
  cp client/python/pyproject.toml "$stamp"
fi

cargo fmt --all -- --check
cargo build --release --workspace --bins
cargo nextest run --release --workspace --no-fail-fast

echo "== python client tests"
FORESIGHTD="$PWD/target/release/foresightd" .venv/bin/python -m pytest -q client/python/tests
