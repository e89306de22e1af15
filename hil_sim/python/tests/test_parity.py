"""Parity with the Rust side: an episode stepped through Python with a recorded action sequence
gives the same observations, rewards and outcome, bit for bit, as ``hil_sim::env`` in Rust
(``hil-sim env-trace``, whose own test checks it against ``Env`` in-process)."""

import json
import os
import pathlib
import subprocess

import numpy as np
import pytest

import hil_sim

ROOT = pathlib.Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def hil_sim_bin():
    """The ``hil-sim`` binary: ``$HIL_SIM_BIN``, else built here with cargo (a no-op when the
    workspace's tests have built it)."""
    if os.environ.get("HIL_SIM_BIN"):
        return os.environ["HIL_SIM_BIN"]
    subprocess.run(["cargo", "build", "--quiet", "--locked", "-p", "hil_sim", "--bin", "hil-sim"], cwd=ROOT, check=True)
    return str(ROOT / "target" / "debug" / "hil-sim")


def rust_trace(binary, tmp_path, cavs, seed, actions, config=None):
    f = tmp_path / f"actions-{cavs}-{seed}.json"
    # float32 → Python float is exact, and json writes a float that reads back as itself.
    f.write_text(json.dumps([[[float(a), float(s)] for a, s in step] for step in actions]))
    # As the Python module steps: the time limit a truncation, without its penalty.
    cmd = [binary, "env-trace", "--cavs", str(cavs), "--seed", str(seed), "--actions", str(f), "--no-time-limit-penalty"]
    if config is not None:
        c = tmp_path / "config.json"
        c.write_text(json.dumps(config))
        cmd += ["--config", str(c)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    lines = [json.loads(line) for line in out.stdout.splitlines()]
    for line in lines:
        line["obs"] = np.frombuffer(bytes.fromhex(line["obs"]), dtype="<f4").reshape(cavs, hil_sim.OBS_DIM)
        line["rewards"] = np.frombuffer(bytes.fromhex(line["rewards"]), dtype="<f4")
    return lines


def python_episode(cavs, seed, rng_seed, config=None, wild=False):
    """Plays ``seed`` through the PettingZoo env; returns the per-step results and the full
    action rows it sent (zeros for slots that were not agents). ``wild``: every fifth action
    outside the box (the env clips it; so must the reference)."""
    env = hil_sim.parallel_env(cavs=cavs, config=config)
    rng = np.random.default_rng(rng_seed)
    obs, infos = env.reset(seed=seed)
    steps = [(obs, None, None, None, infos)]
    rows = []
    while env.agents:
        acts = {a: np.array([rng.uniform(-2.0, 2.0), rng.uniform(-0.05, 0.05)], dtype=np.float32) for a in env.agents}
        if wild and len(rows) % 5 == 0:
            acts = {a: np.array([rng.uniform(-9.0, 5.0), rng.uniform(-1.0, 1.0)], dtype=np.float32) for a in env.agents}
        row = np.zeros((cavs, 2), dtype=np.float32)
        for a, v in acts.items():
            row[int(a[4:])] = v
        rows.append(row)
        steps.append(env.step(acts))
    return steps, rows


CASES = [
    (1, 7, None, False),
    (3, 21, None, False),
    (3, 1004, None, True),
    (2, 55, {"v2i": {"uplink_latency_ms": 150.0, "loss": 0.1}}, False),
    (1, 4, {"scenario": {"timeout_s": 12.0}}, False),  # ends on the time limit
]


@pytest.mark.parametrize("cavs, seed, config, wild", CASES)
def test_python_steps_equal_rust_env_bit_for_bit(hil_sim_bin, tmp_path, cavs, seed, config, wild):
    steps, rows = python_episode(cavs, seed, rng_seed=seed, config=config, wild=wild)
    trace = rust_trace(hil_sim_bin, tmp_path, cavs, seed, rows, config)
    assert len(trace) == len(steps), "one Rust line per Python step (and the reset)"
    seen = set()
    for k, (line, step) in enumerate(zip(trace, steps)):
        obs = step[0]
        # Python's agents are the slots Rust holds active, plus those that just finished (a CAV
        # that arrives on the step the episode ends is not made an agent).
        if not line["done"]:
            assert {f"cav_{n}" for n, a in enumerate(line["active"]) if a} <= set(obs), k
        for agent, o in obs.items():
            n = int(agent[4:])
            assert o.dtype == np.float32
            assert np.array_equal(o.view(np.uint32), line["obs"][n].view(np.uint32)), (k, agent)
            if step[1] is not None:
                # An agent's first step pays it nothing (it took no action yet).
                want = line["rewards"][n] if agent in seen else np.float32(0.0)
                assert np.float32(step[1][agent]).view(np.uint32) == want.view(np.uint32), (k, agent)
        seen |= set(obs)
    last, final = trace[-1], steps[-1]
    assert last["done"] and last["outcome"] in ("success", "collision", "off_road", "timeout")
    terms, truncs, infos = final[2], final[3], final[4]
    for agent in final[0]:
        assert terms[agent] != truncs[agent]
        assert terms[agent] == (infos[agent]["outcome"] in ("success", "collision", "off_road"))
    outcomes = {i["outcome"] for i in infos.values()}
    if last["outcome"] == "success":
        assert outcomes == {"success"}
    else:
        assert last["outcome"] in outcomes, (outcomes, last["outcome"])


def test_gym_env_equals_the_parallel_env_with_one_cav():
    g, p = hil_sim.gym_env(seed=3), hil_sim.parallel_env(cavs=1, seed=3)
    go, _ = g.reset()
    po, _ = p.reset()
    rng = np.random.default_rng(1)
    while True:
        assert np.array_equal(go, po["cav_0"])
        a = np.array([rng.uniform(-2, 2), rng.uniform(-0.05, 0.05)], dtype=np.float32)
        go, gr, gt, gu, gi = g.step(a)
        po, pr, pt, pu, pi = p.step({"cav_0": a})
        assert gr == pr["cav_0"] and gt == pt["cav_0"] and gu == pu["cav_0"] and gi == pi["cav_0"]
        if gt or gu:
            break
