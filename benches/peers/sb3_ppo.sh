#!/usr/bin/env bash
# Stable-Baselines3 PPO (its defaults) on hil_sim's single-CAV env, as an outside check of our
# trainer: see sb3_ppo.py. Makes/updates the venv benches/peers/.venv-rl (git-ignored; torch from
# PyPI is large), builds hil_sim into it and runs sb3_ppo.py; arguments go to the script.
#
# Usage: bash benches/peers/sb3_ppo.sh [--timesteps 300000 --seed 1 --eval-every 20480
#            --eval-episodes 100 --final-episodes 1000 --n-envs 1 --out FILE.jsonl]
# Tiny:  bash benches/peers/sb3_ppo.sh --timesteps 4096 --eval-every 2048 --eval-episodes 5 \
#            --final-episodes 10 --out /tmp/sb3_tiny.jsonl
set -euo pipefail
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/_rl_venv.sh"
rl_venv_setup
export OMP_NUM_THREADS=1
"$py" "$here/sb3_ppo.py" "$@"
