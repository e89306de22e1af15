#!/usr/bin/env bash
# The tests, as the README gives them: every crate's tests, then the Python module's
# (hil_sim/python/test.sh). Needs the Rust toolchain and Python 3.9+ with venv.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --locked
# The parity test compares with the hil-sim that cargo test just built (building it again with
# `-p hil_sim` alone would resolve other features and rebuild its dependencies).
HIL_SIM_BIN="$PWD/target/debug/hil-sim" bash hil_sim/python/test.sh
