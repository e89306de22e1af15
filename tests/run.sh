#!/usr/bin/env bash
# The tests, as the README gives them: every crate's tests, then the Python module's
# (hil_sim/python/test.sh). Needs the Rust toolchain and Python 3.9+ with venv.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --locked
bash hil_sim/python/test.sh
