# Sourced by sb3_ppo.sh and rllib_check.sh: the shared RL venv (benches/peers/.venv-rl, git-ignored).
# `rl_venv_setup [EXTRA_PACKAGE ...]` creates it if missing, puts its bin on PATH (maturin's build
# backend runs `maturin` from PATH), installs the common packages and any extra ones given, then
# builds and installs hil_sim from this repository. Every package comes from PyPI (torch from PyPI
# is the CUDA build: several GB, runs on the CPU here).
#
# Sets: here, repo, venv, py.  Env: PYTHON (the interpreter that makes the venv, default python3).
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="$here/.venv-rl"
py="$venv/bin/python"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

rl_venv_setup() {
    if [[ ! -x "$py" ]]; then
        echo "creating $venv" >&2
        "${PYTHON:-python3}" -m venv "$venv"
    fi
    export PATH="$venv/bin:$PATH"
    "$py" -m pip install --quiet --disable-pip-version-check \
        'maturin>=1.9,<2' numpy gymnasium pettingzoo stable-baselines3 torch matplotlib "$@"
    # --no-build-isolation: build with the maturin just installed rather than fetching another.
    "$py" -m pip install --quiet --disable-pip-version-check --no-build-isolation \
        --force-reinstall --no-deps "$repo/hil_sim/python"
}
