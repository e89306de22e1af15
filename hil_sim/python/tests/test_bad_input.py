"""Bad input: a Python exception naming the problem, never a crash, and the environment still
usable afterwards."""

import json

import numpy as np
import pytest

import hil_sim
from hil_sim import _hil_sim as native


def live_env(cavs=2, seed=3):
    env = hil_sim.parallel_env(cavs=cavs, seed=seed)
    env.reset()
    return env


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"map": "nowhere"}, ["nowhere"]),
        ({"map": "missing.net.xml:7"}, ["missing.net.xml"]),
        ({"map": 3}, ["map"]),
        ({"cavs": 0}, ["cavs", "1 to 8"]),
        ({"cavs": 9}, ["cavs", "1 to 8"]),
        ({"cavs": 2.5}, ["cavs"]),
        ({"cavs": True}, ["cavs"]),
        ({"seed": -1}, ["seed"]),
        ({"seed": 2**64}, ["seed"]),
        ({"config": {"traffic": {"major_rate_vph": -5}}}, ["major_rate_vph"]),
        ({"config": {"no_such_field": 1}}, ["no_such_field"]),
        ({"config": {"dt": "fast"}}, ["dt"]),
        ({"config": [0.5]}, ["config"]),
        ({"config": "[0.5]"}, ["array"]),
        ({"config": "{not json"}, ["config"]),
        ({"config": 7}, ["config", "int"]),
        ({"config": "/no/such/file.json"}, ["config"]),
    ],
)
def test_a_bad_constructor_argument_is_a_value_error_naming_it(kwargs, words):
    with pytest.raises(ValueError) as e:
        hil_sim.parallel_env(**kwargs)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_a_config_file_is_read(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"scenario": {"timeout_s": 30.0}}))
    hil_sim.parallel_env(config=str(p)).reset()
    hil_sim.parallel_env(config=p).reset()
    # A byte-order mark (as some editors write) is read past; numpy scalars in a dict are numbers.
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps({"scenario": {"timeout_s": 30.0}}).encode())
    hil_sim.parallel_env(config=p).reset()
    hil_sim.parallel_env(config=str(p)).reset()
    hil_sim.parallel_env(config={"scenario": {"timeout_s": np.float64(30.0), "parked_max": np.int64(2)}}).reset()
    with pytest.raises(ValueError, match="config: not expressible as JSON"):
        hil_sim.parallel_env(config={"scenario": {"timeout_s": object()}})
    p.write_text(json.dumps({"scenario": {"timeout_s": -1.0}}))
    with pytest.raises(ValueError, match="timeout_s"):
        hil_sim.parallel_env(config=p)


@pytest.mark.parametrize(
    "action, words",
    [
        (np.array([0.1, 0.2, 0.3], dtype=np.float32), ["cav_", "shape (3,)"]),
        ([1.0], ["cav_", "shape (1,)"]),
        (0.5, ["cav_", "shape ()"]),
        (np.zeros((2, 1)), ["cav_", "shape (2, 1)"]),
        ("go", ["cav_"]),
        ([np.nan, 0.0], ["cav_", "not finite"]),
        (np.array([0.0, np.inf], dtype=np.float32), ["cav_", "not finite"]),
        (np.array([-np.inf, 0.0]), ["cav_", "not finite"]),
    ],
)
def test_a_bad_action_is_a_value_error_naming_the_agent_and_changes_nothing(action, words):
    env, twin = live_env(), live_env()
    agent = env.agents[0]
    acts = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
    acts[agent] = action
    with pytest.raises(ValueError) as e:
        env.step(acts)
    for w in words:
        assert w in str(e.value), (w, str(e.value))
    # Nothing was stepped: the environment goes on exactly as its twin that never saw it.
    good = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
    o1 = env.step(good)[0]
    o2 = twin.step(good)[0]
    assert o1.keys() == o2.keys() and all(np.array_equal(o1[a], o2[a]) for a in o1)


def run_gym(action, steps=6):
    g = hil_sim.gym_env(seed=3)
    g.reset()
    return [g.step(action)[0] for _ in range(steps)]


def test_actions_outside_the_box_are_clipped_to_it():
    # −7.5 m/s² lies within the plant's braking (−8) but outside the box (−6): clipped, it acts
    # as −6; −5.9 acts otherwise (so the comparison can tell). The downlink takes one step, so
    # several steps are compared.
    box = run_gym(np.array([-6.0, -0.6], dtype=np.float32))
    assert np.array_equal(run_gym(np.array([-7.5, -0.9], dtype=np.float32)), box)
    assert not np.array_equal(run_gym(np.array([-5.9, -0.6], dtype=np.float32)), box)
    # A finite float64 beyond float32's range is clipped too, not taken for infinity.
    top = run_gym(np.array([3.0, 0.6], dtype=np.float32))
    assert np.array_equal(run_gym(np.array([1e39, 1e39], dtype=np.float64)), top)
    v, w = hil_sim.vector_env(1, cavs=1, seed=3), hil_sim.vector_env(1, cavs=1, seed=3)
    v.reset(), w.reset()
    for _ in range(4):
        o1 = v.step(np.full((1, 1, 2), 1e39))[0]
        o2 = w.step(np.array([[[3.0, 0.6]]], dtype=np.float32))[0]
    assert np.array_equal(o1, o2)


def test_unknown_absent_and_missing_agents_are_value_errors():
    env = live_env(cavs=3, seed=8)
    zero = np.zeros(2, dtype=np.float32)
    with pytest.raises(ValueError, match="unknown agent 'cav_9'"):
        env.step({**{a: zero for a in env.agents}, "cav_9": zero})
    with pytest.raises(ValueError, match="unknown agent 'robot'"):
        env.step({"robot": zero})
    absent = next(a for a in env.possible_agents if a not in env.agents)
    with pytest.raises(ValueError, match=f"{absent} is not driving now"):
        env.step({**{a: zero for a in env.agents}, absent: zero})
    with pytest.raises(ValueError, match="actions missing"):
        env.step({})
    with pytest.raises(ValueError, match="dict"):
        env.step([zero])
    with pytest.raises(ValueError, match="unknown agent"):
        env.action_space("cav_7")
    with pytest.raises(ValueError, match="unknown agent"):
        env.observation_space("nobody")
    env.step({a: zero for a in env.agents})  # still usable


def test_stepping_before_reset_or_after_the_end_is_a_runtime_error():
    env = hil_sim.parallel_env(cavs=1, seed=2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"cav_0": np.zeros(2, dtype=np.float32)})
    env.reset()
    while env.agents:
        env.step({a: np.array([3.0, 0.6], dtype=np.float32) for a in env.agents})
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"cav_0": np.zeros(2, dtype=np.float32)})
    g = hil_sim.gym_env(seed=2)
    with pytest.raises(RuntimeError, match="reset"):
        g.step(np.zeros(2, dtype=np.float32))
    g.reset()
    with pytest.raises(ValueError, match="not finite"):
        g.step(np.array([np.nan, 0.0], dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        g.step(np.zeros(3, dtype=np.float32))


def test_vector_env_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        hil_sim.vector_env(0)
    with pytest.raises(ValueError, match="seed"):
        hil_sim.vector_env(2, seed=-3)
    with pytest.raises(RuntimeError, match="reset"):
        hil_sim.vector_env(1).step(np.zeros((1, 1, 2), dtype=np.float32))
    with pytest.raises(ValueError, match="1 to 4096"):
        hil_sim.vector_env(5000)
    v = hil_sim.vector_env(2, cavs=2)
    v.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 2\), needs \(2, 2, 2\)"):
        v.step(np.zeros((2, 2)))
    a = np.zeros((2, 2, 2), dtype=np.float32)
    a[1, 0, 1] = np.nan
    with pytest.raises(ValueError, match="environment 1, CAV slot 0"):
        v.step(a)
    v.step(np.zeros((2, 2, 2), dtype=np.float32))


def test_the_native_batch_refuses_wrong_buffers_and_indices():
    b = native.Envs("cross4", 2, 1, None)
    b.reset(0, 1)
    obs = np.zeros((2, hil_sim.OBS_DIM), dtype=np.float32)
    r, act, d = np.zeros(2, np.float32), np.zeros(2, np.uint8), np.zeros(1, np.uint8)
    b.read(obs, r, act, d)
    with pytest.raises(ValueError, match="obs: has 10 elements"):
        b.read(np.zeros(10, np.float32), r, act, d)
    ro = obs.copy()
    ro.flags.writeable = False
    with pytest.raises((ValueError, BufferError)):
        b.read(ro, r, act, d)
    with pytest.raises((ValueError, BufferError, TypeError)):
        b.read(obs.astype(np.float64), r, act, d)
    with pytest.raises(ValueError, match="actions: 3 values, need 4"):
        b.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match=r"row 1 \(environment 0, CAV slot 1\) is not finite"):
        b.step(np.array([0, 0, np.nan, 0], np.float32))
    with pytest.raises(IndexError, match="environment 5"):
        b.reset(5, 1)
    with pytest.raises(IndexError, match="environment 1"):
        b.outcome(1)
    with pytest.raises(ValueError, match="1 to 4096"):
        native.Envs("cross4", 1, 0, None)
    with pytest.raises(ValueError, match="CAVs"):
        native.Envs("cross4", 0, 1, None)
    b.step(np.zeros(4, np.float32))
    b.read(obs, r, act, d)
    assert np.all(np.isfinite(obs))
