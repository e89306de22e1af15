#!/usr/bin/env bash
# Issue 6's Table I: every row the README shows, as markdown table rows on stdout.
# Ours: `rsu-train eval` (the deployed code path) with the safety filter on and off, 1 / 2 / 3
# CAVs on each training map (cross4, Town03 junction 730), and 3 CAVs on each unseen map; the
# baselines: `hil-sim episodes` with `rule`, `rule-bev` and `aim`, 1 / 2 / 3 CAVs on each
# training map. The same seeds 1..EPISODES for every row.
# Environment: WEIGHTS (weights/default), EPISODES (10000), ROWS (all | ours | baselines),
# MAPS (the training maps: "cross4 town03:730"), JSON_DIR (when set, each row is also saved there
# as NAME.json: {"policy", "map", "cavs", "command", "result": the command's JSON}, NAME such as
# ours-filter_cross4_3cav or rule-bev_town03-730_1cav; `benches/results.sh` reads them).
# The CARLA rows use the towns built into hil_sim (town05:396, town07:169). Needs python3.
# About 25 minutes for the ours rows at 10,000 episodes on this 2-core machine, 12 for the
# baselines (half each with MAPS=cross4).
set -euo pipefail
cd "$(dirname "$0")/.."
weights=${WEIGHTS:-weights/default}
episodes=${EPISODES:-10000}
rows=${ROWS:-all}
case "$rows" in all | ours | baselines) ;; *) echo "ROWS must be all, ours or baselines" >&2; exit 2 ;; esac
cargo build --release -q -p trainer -p hil_sim
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
n=0
# The training maps, each with every row: cross4 and CARLA Town03's junction 730 (override with
# MAPS="cross4").
read -r -a maps <<< "${MAPS:-cross4 town03:730}"
map_label() { case "$1" in town03:730) echo "Town03 junction 730" ;; *) echo "$1" ;; esac; }
row() { # LABEL MAP_LABEL CAVS -- COMMAND...
    local label=$1 map=$2 cavs=$3
    shift 4
    n=$((n + 1))
    "$@" --json > "$out/$n.json"
    printf '%s\t%s\t%s\n' "$label" "$map" "$cavs" > "$out/$n.label"
    if [ -n "${JSON_DIR:-}" ]; then
        python3 - "$JSON_DIR" "$out/$n.json" "$label" "$map" "$cavs" "$@" --json <<'EOF'
import json, os, shlex, sys
dir_, raw, label, map_, cavs, argv = *sys.argv[1:6], sys.argv[6:]
arg = lambda k: argv[argv.index(k) + 1] if k in argv else None
who = arg("--controller") or ("ours-nofilter" if "--no-safety" in argv else "ours-filter")
name = f"{who}_{arg('--map').replace(':', '-')}_{cavs}cav"
row = {"policy": label, "map": map_, "cavs": int(cavs), "command": shlex.join(argv),
       "result": json.load(open(raw))}
os.makedirs(dir_, exist_ok=True)
with open(os.path.join(dir_, name + ".json"), "w") as f:
    json.dump(row, f, indent=1)
    f.write("\n")
EOF
    fi
}
if [ "$rows" != baselines ]; then
    for map in "${maps[@]}"; do
        for filter in on off; do
            for cavs in 1 2 3; do
                if [ $filter = on ]; then label="ours (safety filter on)"; extra=(); else label="ours, no filter"; extra=(--no-safety); fi
                row "$label" "$(map_label "$map")" "$cavs" -- target/release/rsu-train eval \
                    --weights "$weights" --map "$map" --cavs "$cavs" --episodes "$episodes" \
                    --seed 1 "${extra[@]}"
            done
        done
    done
    row "ours (filter on), unseen" skew 3 -- target/release/rsu-train eval --weights "$weights" \
        --map skew --cavs 3 --episodes "$episodes" --seed 1
    for town in Town05:396 Town07:169; do
        short=$(echo "${town%%:*}" | tr 'A-Z' 'a-z'):${town##*:}
        row "ours (filter on), unseen" "${town%%:*} junction ${town##*:}" 3 -- \
            target/release/rsu-train eval --weights "$weights" --map "$short" \
            --cavs 3 --episodes "$episodes" --seed 1
    done
fi
if [ "$rows" != ours ]; then
    for map in "${maps[@]}"; do
        for controller in rule rule-bev aim; do
            for cavs in 1 2 3; do
                row "\`$controller\`" "$(map_label "$map")" "$cavs" -- target/release/hil-sim \
                    episodes --controller "$controller" --map "$map" --cavs "$cavs" \
                    --episodes "$episodes" --seed 1 --threads 2
            done
        done
    done
fi
python3 - "$out" "$n" <<'EOF'
import json, sys
sys.path.insert(0, "benches")
from results_md import TABLE_HEADER, table_row  # one formatting of a row, for both scripts
out, n = sys.argv[1], int(sys.argv[2])
print(TABLE_HEADER)
for i in range(1, n + 1):
    label, map_, cavs = open(f"{out}/{i}.label").read().rstrip("\n").split("\t")
    r = json.load(open(f"{out}/{i}.json"))
    print(table_row({"policy": label, "map": map_, "cavs": cavs, "result": r}))
EOF
