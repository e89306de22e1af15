#!/usr/bin/env bash
# The README's baseline table: rule, rule-bev and aim × 1/2/3 CAVs × cross4 and CARLA Town03's
# junction 730, 2,000 episodes each, seeds 1..2000 (the same seeds for every controller).
# Prints one JSON line per run to baselines.jsonl and a Markdown table to stdout.
# Town03 is built into hil_sim (town03:730). Needs python3 for the table.
set -euo pipefail
cd "$(dirname "$0")/../.."
EPISODES=${EPISODES:-2000}
cargo build --release -q -p hil_sim --bin hil-sim
out=target/baselines.jsonl
: > "$out"
maps=(cross4 town03:730)
for map in "${maps[@]}"; do
    for cavs in 1 2 3; do
        for c in rule rule-bev aim; do
            target/release/hil-sim episodes --map "$map" --cavs "$cavs" --controller "$c" \
                --episodes "$EPISODES" --seed 1 --json 2>/dev/null >> "$out"
        done
    done
done
python3 - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print("| map | CAVs | controller | failure rate [95 % CI] | collisions (CAV / occluded) | timeouts | mean travel time ± 95 % |")
print("|---|---|---|---|---|---|---|")
for d in rows:
    m = d["map"].split("/")[-1]
    lo, hi = d["failure_rate_ci95"]
    tt = d["mean_travel_time_s"]; h = d["mean_travel_time_ci95_half_s"]
    print(f"| {m} | {d['cavs']} | {d['controller']} | {100*d['failure_rate']:.2f} % [{100*lo:.2f}, {100*hi:.2f}] | "
          f"{d['collisions']} ({d['cav_collisions']} / {d['cav_collisions_with_occluded']}) | {d['timeouts']} | "
          f"{tt:.2f} ± {h:.2f} s |")
PY
