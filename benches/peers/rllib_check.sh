#!/usr/bin/env bash
# RLlib (Ray) takes hil_sim's PettingZoo ParallelEnv through its ParallelPettingZooEnv wrapper:
# two tiny PPO iterations, one policy shared by 3 CAVs, Ray on one CPU (see rllib_check.py for
# what the installed wrapper gets wrong with agents that join mid-episode, and the adapter).
# Uses the venv of sb3_ppo.sh (benches/peers/.venv-rl) and installs ray[rllib] on top. Note: Ray
# pins gymnasium (ray 2.61.0: gymnasium==1.2.2), so after this the shared venv has that
# gymnasium, also for sb3_ppo.sh (whose final line records the version it ran with).
#
# Usage: bash benches/peers/rllib_check.sh [--iters 2 --cavs 3 --train-batch 500 --minibatch 100
#            --epochs 2 --seed 100001 --raw-wrapper]
set -euo pipefail
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/_rl_venv.sh"
rl_venv_setup 'ray[rllib]'
export OMP_NUM_THREADS=1
"$py" "$here/rllib_check.py" "$@"
