#!/usr/bin/env bash
# hil_sim's Python environments against highway-env's intersection, environment steps per second
# from Python (see py_throughput.py). Builds the hil_sim module into benches/peers/.venv (with
# highway-env from PyPI) and runs the comparison; extra arguments go to the script.
#
# Usage: bash benches/peers/py_throughput.sh [--rounds 3 --seconds 5 --cavs 3]
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="$here/.venv"
if [[ ! -x "$venv/bin/python" ]]; then
    python3 -m venv "$venv"
fi
export PATH="$venv/bin:$PATH"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check 'maturin>=1.9,<2' numpy gymnasium pettingzoo highway-env
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-build-isolation --force-reinstall --no-deps "$repo/hil_sim/python"
"$venv/bin/python" "$here/py_throughput.py" "$@"
