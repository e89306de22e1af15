#!/usr/bin/env bash
# Issue 6's evaluation-speed target: `rsu-train eval` of the shipped weights, 10,000 episodes x 3
# CAVs on cross4 (2 threads), run ROUNDS times. Prints each run's `wall_s` and the median, and
# fails if two runs' summaries differ in anything but the timing keys (the evaluation is seeded).
# About 2 minutes a round. Environment: ROUNDS (default 3), EPISODES (10000), WEIGHTS
# (weights/default), CAVS (3).
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${ROUNDS:-3}
episodes=${EPISODES:-10000}
weights=${WEIGHTS:-weights/default}
cavs=${CAVS:-3}
cargo build --release -q -p trainer --bin rsu-train
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for i in $(seq "$rounds"); do
    target/release/rsu-train eval --weights "$weights" --map cross4 --cavs "$cavs" \
        --episodes "$episodes" --seed 1 --json > "$out/$i.json"
done
python3 - "$out" "$rounds" "$episodes" "$cavs" <<'EOF'
import json, statistics, sys
out, rounds, episodes, cavs = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
runs = [json.load(open(f"{out}/{i}.json")) for i in range(1, rounds + 1)]
timing = ("wall_s", "vehicle_steps_per_s")
strip = [{k: v for k, v in r.items() if k not in timing} for r in runs]
if any(s != strip[0] for s in strip):
    sys.exit("error: the runs' summaries differ beyond their timing keys")
walls = [r["wall_s"] for r in runs]
print(f"{episodes} episodes x {cavs} CAVs: wall_s " + ", ".join(f"{w:.1f}" for w in walls)
      + f"; median {statistics.median(walls):.1f} s (target 120 s);"
      + f" failure rate {runs[0]['failure_rate']:.4f}")
EOF
