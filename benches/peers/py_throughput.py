"""Environment throughput from Python: hil_sim's PettingZoo env and vector env against
highway-env's intersection-multi-agent-v0, random actions, 3 controlled vehicles, one process
(one core), rounds interleaved so that both see the same machine load.

The road users per step (vehicles, CAVs and pedestrians on the map) are reported for each.
An agent-step is one controlled vehicle's observation → action → reward; resets are included in
the time. For highway-env, two settings: its defaults (1 policy step per simulated second, 15
physics steps inside), and 10 policy steps per simulated second with one physics step each, which
is hil_sim's 0.1 s step. Prints a table and one JSON line.
"""

import argparse
import json
import platform
import statistics
import time
import warnings

import numpy as np

import hil_sim


def ours_parallel(seconds, cavs, seed):
    env = hil_sim.parallel_env(cavs=cavs, seed=seed)
    rng = np.random.default_rng(seed)
    lo, hi = np.array(hil_sim.ACTION_LOW, np.float32), np.array(hil_sim.ACTION_HIGH, np.float32)
    # Random actions drawn in blocks: drawing each step's apart costs ~30 µs of numpy calls,
    # more than half of what the environment's step costs, and is not the environment's time.
    block = 4096
    draws = rng.uniform(lo, hi, size=(block, cavs, 2)).astype(np.float32)
    agent_steps = steps = episodes = users = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        env.reset()
        episodes += 1
        while env.agents:
            if steps % block == block - 1:
                draws = rng.uniform(lo, hi, size=(block, cavs, 2)).astype(np.float32)
            acting = len(env.agents)
            env.step(dict(zip(env.agents, draws[steps % block])))
            agent_steps += acting
            steps += 1
            if steps % 50 == 0:
                users += sum(env._batch.native.road_users(0))
    dt = time.perf_counter() - t0
    return {"agent_steps_per_s": agent_steps / dt, "steps_per_s": steps / dt, "episodes": episodes,
            "agents_per_step": agent_steps / max(steps, 1), "road_users_per_step": users / max(steps // 50, 1)}


def ours_vector(seconds, cavs, seed, n):
    env = hil_sim.vector_env(n, cavs=cavs, seed=seed)
    rng = np.random.default_rng(seed)
    lo, hi = np.array(hil_sim.ACTION_LOW, np.float32), np.array(hil_sim.ACTION_HIGH, np.float32)
    _, info = env.reset()
    active = info["active"]
    agent_steps = steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = rng.uniform(lo, hi, size=(n, cavs, 2)).astype(np.float32)
        agent_steps += int(active.sum())
        _, _, _, _, info = env.step(a)
        active = info["active"]
        steps += 1
    dt = time.perf_counter() - t0
    return {"agent_steps_per_s": agent_steps / dt, "steps_per_s": steps * n / dt}


def highway(seconds, cavs, seed, policy_hz, sim_hz, scene=None):
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("intersection-multi-agent-v0")
    env.unwrapped.configure({"controlled_vehicles": cavs, "policy_frequency": policy_hz, "simulation_frequency": sim_hz, **(scene or {})})
    env.reset(seed=seed)
    env.action_space.seed(seed)
    agent_steps = steps = episodes = users = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        agent_steps += len(env.unwrapped.controlled_vehicles)
        users += len(env.unwrapped.road.vehicles)
        if term or trunc:
            env.reset()
            episodes += 1
    dt = time.perf_counter() - t0
    return {"agent_steps_per_s": agent_steps / dt, "steps_per_s": steps / dt, "episodes": episodes,
            "road_users_per_step": users / max(steps, 1)}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=5.0, help="per measurement")
    p.add_argument("--cavs", type=int, default=3)
    p.add_argument("--vector-n", type=int, default=64)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-highway", action="store_true")
    a = p.parse_args()
    runs = {"hil_sim parallel_env": [], f"hil_sim vector_env({a.vector_n})": []}
    if not a.no_highway:
        runs["highway-env defaults (1 Hz policy, 15 Hz sim)"] = []
        runs["highway-env at 10 Hz (10 Hz policy, 10 Hz sim)"] = []
        runs["highway-env at 10 Hz, hil_sim's scene size"] = []
    for r in range(a.rounds):
        runs["hil_sim parallel_env"].append(ours_parallel(a.seconds, a.cavs, a.seed + r))
        runs[f"hil_sim vector_env({a.vector_n})"].append(ours_vector(a.seconds, a.cavs, a.seed + r, a.vector_n))
        if not a.no_highway:
            runs["highway-env defaults (1 Hz policy, 15 Hz sim)"].append(highway(a.seconds, a.cavs, a.seed + r, 1, 15))
            runs["highway-env at 10 Hz (10 Hz policy, 10 Hz sim)"].append(highway(a.seconds, a.cavs, a.seed + r, 10, 10))
            # Fewer background vehicles, so that the road users per step match hil_sim's cross4
            # (about 6 with 3 CAVs, pedestrians included; highway-env's defaults keep 10–13).
            runs["highway-env at 10 Hz, hil_sim's scene size"].append(
                highway(a.seconds, a.cavs, a.seed + r, 10, 10, {"initial_vehicle_count": 1, "spawn_probability": 0.1}))
    med = {k: statistics.median(x["agent_steps_per_s"] for x in v) for k, v in runs.items()}
    ours = med["hil_sim parallel_env"]
    print(f"{'environment':52} {'agent-steps/s (median)':>24} {'ours/them':>10}")
    for k, v in med.items():
        ratio = "" if k.startswith("hil_sim") else f"{ours / v:10.0f}"
        print(f"{k:52} {v:24.0f} {ratio}")
    extra = {k: {kk: statistics.median(x[kk] for x in v) for kk in v[0] if kk != "agent_steps_per_s"} for k, v in runs.items()}
    print(json.dumps({"cavs": a.cavs, "rounds": a.rounds, "seconds": a.seconds, "median_agent_steps_per_s": med,
                      "other_medians": extra, "python": platform.python_version(), "hil_sim": hil_sim.__version__}))


if __name__ == "__main__":
    main()
