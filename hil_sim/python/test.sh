#!/usr/bin/env bash
# Builds the `hil_sim` Python module into a virtual environment and runs its tests (PettingZoo's
# and Gymnasium's API checks, parity with the Rust environment, bad input). Needs Rust and
# Python 3.9+ with venv; every Python package comes from PyPI: maturin, numpy, gymnasium,
# pettingzoo, pytest. The environment is kept in target/python-venv for the next run.
set -euo pipefail
cd "$(dirname "$0")/../.."

venv=target/python-venv
py=${PYTHON:-python3}
# The build backend runs `maturin` from PATH.
export PATH="$PWD/$venv/bin:$PATH"
if [ ! -x "$venv/bin/python" ]; then
    "$py" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
    'maturin>=1.9,<2' numpy gymnasium pettingzoo pytest
# --no-build-isolation: build with the maturin just installed rather than fetching another.
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-build-isolation \
    --force-reinstall --no-deps ./hil_sim/python
"$venv/bin/python" -m pytest -q hil_sim/python/tests "$@"
