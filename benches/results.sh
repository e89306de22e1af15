#!/usr/bin/env bash
# Issue 25: one command measures the results and writes docs/RESULTS.md from their JSON, with the
# machine and the commit they were measured on.
#
#   bash benches/results.sh [--quick] [--with-jitter] [--with-peers]
#
# Runs, in order: Table I and the unseen maps (`benches/table1.sh`, every row's JSON kept), the
# tick latency (`rsu bench`, 1 / 3 / 8 CAVs, safety filter off and on, the shipped weights), the
# evaluation speed (`rsu-train eval`, 10,000 episodes x 3 CAVs on cross4, SPEED_ROUNDS times).
# Options: --with-jitter adds `benches/jitter.sh` (real-time priority: root; about 8 minutes),
# --with-peers adds `benches/peers/run.sh` (ONNX Runtime from PyPI into a venv); both off by
# default. --quick: 200 episodes a row, 5,000 ticks, 1,000 episodes for the speed (a couple of
# minutes; the header says so, and such a RESULTS.md is a check, not results). The ablations are
# training runs and are not run here.
#
# Environment (defaults full / --quick): EPISODES (10000 / 200), TICKS (50000 / 5000),
# SPEED_EPISODES (10000 / 1000), SPEED_ROUNDS (3 / 1), WEIGHTS (weights/default), MAPS (the
# training maps, "cross4 town03:730"), BENCH_CAVS ("1 3 8").
#
# The raw JSON of every measurement is kept in target/results/ (meta.json: date, commit, machine,
# settings, each step's duration; provenance.json: the weights' provenance as measured; table1/,
# bench/, eval_speed/, jitter.jsonl, peers.json); `python3 benches/results_md.py` rewrites
# docs/RESULTS.md from it alone. Nothing is replaced until every measurement has finished: the
# run measures into target/results.new/, and only then does it move it to target/results/ and the
# new RESULTS.md into place. Full settings: 35–65 minutes on this 2-core machine (1 h 06 min on 2026-12-20, 34 min on 2026-12-25 on an AVX-512 host).
set -euo pipefail
cd "$(dirname "$0")/.."

quick=0 jitter=0 peers=0
for a in "$@"; do
    case "$a" in
        --quick) quick=1 ;;
        --with-jitter) jitter=1 ;;
        --with-peers) peers=1 ;;
        -h | --help) sed -n '2,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "$0"; exit 0 ;;
        *) echo "results.sh: unknown option $a (see --help)" >&2; exit 2 ;;
    esac
done
if [ $quick = 1 ]; then
    episodes=${EPISODES:-200} ticks=${TICKS:-5000}
    speed_episodes=${SPEED_EPISODES:-1000} speed_rounds=${SPEED_ROUNDS:-1}
else
    episodes=${EPISODES:-10000} ticks=${TICKS:-50000}
    speed_episodes=${SPEED_EPISODES:-10000} speed_rounds=${SPEED_ROUNDS:-3}
fi
weights=${WEIGHTS:-weights/default}
maps=${MAPS:-cross4 town03:730}
read -r -a bench_cavs <<< "${BENCH_CAVS:-1 3 8}"
[ -f "$weights/provenance.json" ] || { echo "results.sh: no $weights/provenance.json" >&2; exit 2; }
command -v python3 > /dev/null || { echo "results.sh: needs python3" >&2; exit 2; }

stage=target/results.new
md_tmp=docs/.RESULTS.md.$$
rm -rf "$stage"
mkdir -p "$stage/table1" "$stage/bench" "$stage/eval_speed"
trap 'rc=$?; rm -f "$md_tmp"; [ $rc = 0 ] || echo "results.sh: FAILED (exit $rc); docs/RESULTS.md and target/results/ are unchanged, the partial measurements are in $stage/" >&2' EXIT

log() { echo "results.sh: $(date -u +%H:%M:%S) $*" >&2; }
steps=()
step() { # NAME COMMAND...: runs it, records its duration
    local name=$1 t0
    shift
    log "$name …"
    t0=$(date +%s.%N)
    "$@"
    steps+=("$name=$(python3 -c "import sys; print(round(float(sys.argv[2]) - float(sys.argv[1]), 1))" "$t0" "$(date +%s.%N)")")
}

# Where and on what: before anything runs (the commit and the tree are those the binaries are
# built from below).
meta() { # start | finish
    python3 - "$1" "$stage/meta.json" "$quick" "$jitter" "$peers" "$episodes" "$ticks" \
        "$speed_episodes" "$speed_rounds" "$weights" "$maps" "${bench_cavs[*]}" "${steps[@]}" <<'EOF'
import datetime, json, os, platform, subprocess, sys
mode, path, quick, jitter, peers, episodes, ticks, speed_episodes, speed_rounds, weights, maps, \
    bench_cavs, *steps = sys.argv[1:]
def out(*cmd, strip=True):
    try:
        text = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        return text.strip() if strip else text
    except (OSError, subprocess.CalledProcessError):
        return None
now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
load = open("/proc/loadavg").read().split()[:3]
if mode == "start":
    lscpu = {}
    for line in (out("lscpu") or "").splitlines():
        k, _, v = line.partition(":")
        lscpu[k.strip()] = v.strip()
    mem_kib = next(int(l.split()[1]) for l in open("/proc/meminfo") if l.startswith("MemTotal:"))
    # The tree as the binaries are built from it; a RESULTS.md left by an earlier run does not
    # count as a change.
    dirty = out("git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                ":(exclude)docs/RESULTS.md", strip=False) or ""
    meta = {
        "started_utc": now,
        "quick": quick == "1",
        "commit": out("git", "rev-parse", "HEAD"),
        "commit_date": out("git", "log", "-1", "--format=%cI"),
        "commit_subject": out("git", "log", "-1", "--format=%s"),
        "dirty": bool(dirty),
        "dirty_files": [l[3:] for l in dirty.splitlines()],
        "machine": {
            "cpu_model": lscpu.get("Model name"),
            "cpus": int(out("nproc") or 0),
            "threads_per_core": lscpu.get("Thread(s) per core"),
            "hypervisor": lscpu.get("Hypervisor vendor"),
            "mem_gib": round(mem_kib / 2**20, 1),
            "kernel": f"{platform.system()} {platform.release()}",
            "rustc": out("rustc", "--version"),
            "python": platform.python_version(),
            "loadavg_start": load,
        },
        "settings": {
            "episodes": int(episodes), "ticks": int(ticks), "speed_episodes": int(speed_episodes),
            "speed_rounds": int(speed_rounds), "weights": weights, "maps": maps.split(),
            "bench_cavs": [int(c) for c in bench_cavs.split()],
            "with_jitter": jitter == "1", "with_peers": peers == "1",
        },
    }
else:
    meta = json.load(open(path))
    meta["finished_utc"] = now
    meta["machine"]["loadavg_end"] = load
    meta["steps_s"] = {k: float(v) for k, v in (s.split("=", 1) for s in steps)}
with open(path, "w") as f:
    json.dump(meta, f, indent=1)
    f.write("\n")
EOF
}
meta start
cp "$weights/provenance.json" "$stage/provenance.json"
log "commit $(git rev-parse --short HEAD)$(python3 -c 'import json,sys; print(" (dirty tree)" if json.load(open(sys.argv[1]))["dirty"] else "")' "$stage/meta.json"), load average $(cut -d' ' -f1-3 /proc/loadavg)"

step build cargo build --release -q -p trainer -p hil_sim -p runtime

# Table I, the unseen maps: table1.sh's stdout (the same rows) is kept beside the JSON.
step table1 env WEIGHTS="$weights" EPISODES="$episodes" MAPS="$maps" ROWS=all \
    JSON_DIR="$stage/table1" bash benches/table1.sh > "$stage/table1.md"

# Tick latency: the shipped weights, filter off then on.
bench() {
    local cavs filter extra
    for filter in off on; do
        for cavs in "${bench_cavs[@]}"; do
            if [ $filter = off ]; then extra=(--no-safety); else extra=(); fi
            target/release/rsu bench --cavs "$cavs" --ticks "$ticks" --weights "$weights" --json \
                "${extra[@]}" > "$stage/bench/cavs${cavs}_filter$filter.json"
        done
    done
}
step bench bench

# Evaluation speed (benches/eval_speed.sh's measurement): the runs' summaries must agree.
speed() {
    local i
    for i in $(seq "$speed_rounds"); do
        target/release/rsu-train eval --weights "$weights" --map cross4 --cavs 3 \
            --episodes "$speed_episodes" --seed 1 --json > "$stage/eval_speed/round$i.json"
    done
}
step eval_speed speed

if [ $jitter = 1 ]; then
    jitter_args=(--json "$PWD/$stage/jitter.jsonl")
    [ $quick = 0 ] || jitter_args+=(--quick)
    step jitter bash benches/jitter.sh "${jitter_args[@]}" > "$stage/jitter.md"
fi
if [ $peers = 1 ]; then
    peers_args=()
    [ $quick = 0 ] || peers_args+=(--iters 2000)
    step peers bash benches/peers/run.sh "${peers_args[@]}" > "$stage/peers.txt"
    tail -n 1 "$stage/peers.txt" > "$stage/peers.json"
fi

meta finish
python3 benches/results_md.py --dir "$stage" --out "$md_tmp"
rm -rf target/results
mv "$stage" target/results
mv "$md_tmp" docs/RESULTS.md
log "wrote docs/RESULTS.md (raw JSON in target/results/)"
