#!/usr/bin/env bash
# Compare the RSU policy with ONNX Runtime on the same random weights: same actions (<= 1e-4),
# then single-sample and batch-3 latency of both in one run. See README.md beside this file.
#
# Usage: bash benches/peers/run.sh [extra onnx_compare.py options, e.g. --iters 5000]
# Env:   RSU_BIN   the rsu binary (default: target/release/rsu in the repository)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
rsu="${RSU_BIN:-$repo/target/release/rsu}"

if [[ ! -x "$rsu" ]]; then
    echo "error: no rsu binary at $rsu" >&2
    echo "build it with: cargo build --release -p runtime   (or point RSU_BIN at one)" >&2
    exit 2
fi

venv="$here/.venv"
if [[ ! -x "$venv/bin/python" ]]; then
    echo "creating $venv" >&2
    python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check onnxruntime onnx numpy

tmp="$(mktemp -d "${TMPDIR:-/tmp}/rsu-peers.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT

"$rsu" random-weights --seed 1 --out "$tmp" >/dev/null
"$venv/bin/python" "$here/onnx_compare.py" --rsu "$rsu" "$tmp/left.rsuw" "$@"
