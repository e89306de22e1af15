"""One plot of learning curves over agent-steps: Stable-Baselines3 PPO (sb3_ppo.py's JSON lines)
and our trainer's online stage (rsu-train's online.csv: `eval_success_rate` after each evaluated
update, x the transitions summed so far). Every point is the deterministic policy's success rate
on the same evaluation episodes (cross4 seeds 1…N, no safety filter).

Usage: python plot_peer.py --out FILE.svg [--sb3 LABEL=FILE.jsonl]... [--ours LABEL=online.csv[@STEPS0:RATE0]]...
"""

import argparse
import csv
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def sb3_curve(path):
    xs, ys = [], []
    with open(path, encoding="utf-8") as f:
        for line in f:
            r = json.loads(line)
            if r.get("final"):
                continue
            xs.append(r["timesteps"])
            ys.append(r["success_rate"])
    return xs, ys


def ours_curve(spec):
    path, _, start = spec.partition("@")
    xs, ys = [], []
    if start:
        x0, y0 = start.split(":")
        xs.append(float(x0))
        ys.append(float(y0))
    steps = 0
    with open(path, encoding="utf-8", newline="") as f:
        for row in csv.DictReader(f):
            steps += int(row["transitions"])
            if row["eval_success_rate"]:
                xs.append(steps)
                ys.append(float(row["eval_success_rate"]))
    return xs, ys


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--sb3", action="append", default=[], help="LABEL=FILE.jsonl")
    p.add_argument("--ours", action="append", default=[], help="LABEL=online.csv[@STEPS0:RATE0]")
    p.add_argument("--title", default="cross4, 1 CAV with traffic: deterministic policy, no safety filter")
    a = p.parse_args()
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for spec in a.sb3:
        label, _, path = spec.partition("=")
        ax.plot(*sb3_curve(path), marker="o", ms=3, label=label)
    for spec in a.ours:
        label, _, rest = spec.partition("=")
        ax.plot(*ours_curve(rest), marker="s", ms=3, label=label)
    ax.set_xlabel("agent-steps (training)")
    ax.set_ylabel("success rate, evaluation seeds")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.set_title(a.title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
