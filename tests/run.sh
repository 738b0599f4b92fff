#!/usr/bin/env bash
# The project's test command (README.md): builds everything in release, runs every Rust
# test with nextest, then the Python client's tests if its venv (.venv) exists.
set -euo pipefail
cd "$(dirname "$0")/.."
export MATMUL_NUM_THREADS=1

cargo fmt --all -- --check
cargo build --release --workspace --bins
cargo nextest run --release --workspace --no-fail-fast

if [ -x .venv/bin/python ] && [ -d client/python/tests ]; then
  FORESIGHTD="$PWD/target/release/foresightd" .venv/bin/python -m pytest -q client/python/tests
fi
