"""The interfaces' contracts: PettingZoo's and Gymnasium's own checks, spaces, seeds, episode
rules, tokens, the vector form and the GIL."""

import sys
import threading
import time
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

import hil_sim


def random_actions(env, rng):
    lo, hi = np.array(hil_sim.ACTION_LOW), np.array(hil_sim.ACTION_HIGH)
    return {a: rng.uniform(lo, hi).astype(np.float32) for a in env.agents}


def gentle_actions(env, rng):
    """Actions that keep CAVs on the road for a while (random ones leave it within seconds)."""
    return {a: np.array([rng.uniform(-1.0, 1.5), rng.uniform(-0.03, 0.03)], dtype=np.float32) for a in env.agents}


def test_pettingzoo_parallel_api_test_passes_without_warnings():
    env = hil_sim.parallel_env(cavs=3, seed=11)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(100 + i)  # the test samples actions from them
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=1000)
    mine = {str(w.message) for w in caught if "pettingzoo" in w.filename}
    # One warning is by design: when the first CAV's collision ends the episode before a later
    # CAV has reached the RSU's frame, that CAV never was an agent of the episode, so it is
    # neither terminated nor truncated (giving it either would be the other warning, "Agent was
    # given … but was dead last turn").
    assert mine <= {"No agents present but not all possible_agents are terminated or truncated"}


def test_pettingzoo_parallel_seed_test_passes():
    parallel_seed_test(lambda: hil_sim.parallel_env(cavs=3, seed=5))


def test_gymnasium_check_env_passes_on_gym_env():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(hil_sim.gym_env(seed=3), skip_render_check=True)
    left = [str(w.message) for w in caught if "gymnasium" in w.filename]
    # The one advisory left: the action box is the deployed limits (−6…3 m/s², ±0.6 rad/s), not
    # [-1, 1]; a library that wants it normalised wraps it (gymnasium's RescaleAction).
    assert all("symmetric and normalized" in m for m in left), left


def test_spaces_are_the_layout_and_the_deployed_limits():
    env = hil_sim.parallel_env(cavs=2)
    assert env.possible_agents == ["cav_0", "cav_1"]
    o, a = env.observation_space("cav_0"), env.action_space("cav_1")
    assert o.shape == (hil_sim.OBS_DIM,) and o.dtype == np.float32
    assert np.all(o.low == -hil_sim.CLIP) and np.all(o.high == hil_sim.CLIP)
    assert a.shape == (2,) and a.dtype == np.float32
    assert a.low.tolist() == [-6.0, pytest.approx(-0.6)] and a.high.tolist() == [3.0, pytest.approx(0.6)]
    assert hil_sim.OBS_DIM == hil_sim.CORE_DIM + hil_sim.K_VEH * hil_sim.VEH_DIM + hil_sim.P_PED * hil_sim.PED_DIM + 7
    assert "rsu-obs v2" in hil_sim.LAYOUT_DESCRIPTION


def test_observations_stay_in_their_box_and_rewards_are_finite():
    env = hil_sim.parallel_env(cavs=3, seed=100)
    rng = np.random.default_rng(0)
    space = env.observation_space("cav_0")
    seen = 0
    for _ in range(15):
        obs, _ = env.reset()
        while env.agents:
            for o in obs.values():
                assert space.contains(o), o[(o < -hil_sim.CLIP) | (o > hil_sim.CLIP)]
                seen += 1
            obs, rew, _, _, _ = env.step(gentle_actions(env, rng))
            assert all(np.isfinite(r) for r in rew.values())
    assert seen > 500


def play(env, seed, rng_seed, policy=gentle_actions):
    rng = np.random.default_rng(rng_seed)
    obs, infos = env.reset(seed=seed)
    trace = [(sorted(obs), [obs[a].tobytes() for a in sorted(obs)])]
    last = None
    while env.agents:
        obs, rew, term, trunc, infos = env.step(policy(env, rng))
        trace.append((sorted(obs), [obs[a].tobytes() for a in sorted(obs)], sorted(rew.items()), sorted(term.items()), sorted(trunc.items())))
        last = infos
    return trace, last


def test_the_same_seed_gives_the_same_episode_and_reset_without_a_seed_plays_the_next():
    a, b = hil_sim.parallel_env(cavs=3), hil_sim.parallel_env(cavs=3)
    assert play(a, 42, 1) == play(b, 42, 1)
    assert play(a, 43, 1) != play(a, 42, 1)
    # reset() after reset(seed=42) plays 43.
    a.reset(seed=42)
    a.reset()
    assert a.episode_seed == 43
    fresh = hil_sim.parallel_env(cavs=3, seed=9)
    fresh.reset()
    assert fresh.episode_seed == 9


def test_agents_end_with_an_outcome_and_a_time_limit_is_a_truncation():
    env = hil_sim.parallel_env(cavs=3, seed=200)
    rng = np.random.default_rng(2)
    outcomes = set()
    for _ in range(25):
        env.reset()
        while env.agents:
            obs, rew, term, trunc, infos = env.step(gentle_actions(env, rng))
            for a in obs:
                assert not (term[a] and trunc[a])
                if term[a] or trunc[a]:
                    out = infos[a]["outcome"]
                    outcomes.add(out)
                    assert infos[a]["role"] in ("left", "straight", "right")
                    # Its own end terminates it; any other end truncates it.
                    assert term[a] == (out in ("success", "collision", "off_road")), (out, term[a], trunc[a])
                    if out == "collision":
                        assert infos[a]["collided_with"] in ("cav", "car", "truck", "bicycle", "pedestrian")
    assert {"collision", "off_road"} & outcomes, outcomes


def test_a_standing_cav_times_out_as_a_truncation():
    # Full braking from the start: the CAV never reaches the junction; the episode ends on the
    # scenario's timeout, which is a truncation, not a termination.
    env = hil_sim.gym_env(seed=4, config={"scenario": {"timeout_s": 20.0}})
    env.reset()
    r = 0.0
    for _ in range(10_000):
        prev = r
        obs, r, term, trunc, info = env.step(np.array([-6.0, 0.0], dtype=np.float32))
        if term or trunc:
            break
    assert trunc and not term and info["outcome"] == "timeout"
    # The time limit is a truncation, so the last step carries no timeout penalty: it pays what
    # the standing steps before it paid (the time penalty and the rest, no −penalty term).
    assert r > prev - 1.0, (r, prev)


def test_a_cav_through_the_junction_terminates_with_success():
    from hil_sim import _hil_sim

    # Drive with the plant's own lane-keeping is not offered to Python, so steer nothing and
    # hold a modest speed on a straight route: find a seed whose CAV goes straight on.
    env = hil_sim.gym_env(config={"traffic": {"major_rate_vph": 0, "minor_rate_vph": 0},
                                  "pedestrians": {"rate_per_crosswalk_ph": 0},
                                  "scenario": {"parked_share": 0, "conflict_share": 0},
                                  "bev": {"false_positives_per_frame": 0}})
    for seed in range(1, 60):
        obs, info = env.reset(seed=seed)
        if info["role"] != "straight":
            continue
        while True:
            speed = obs[0] * 15.0
            a = np.array([1.0 if speed < 8.0 else 0.0, 0.0], dtype=np.float32)
            obs, r, term, trunc, info = env.step(a)
            if term or trunc:
                break
        if info["outcome"] == "success":
            assert term and not trunc and r > 0
            return
    pytest.fail("no straight-on CAV got through an empty junction by holding its lane")


def test_tokens_are_the_observation_split_for_the_attention_branch():
    env = hil_sim.parallel_env(cavs=3, seed=30, tokens=True)
    rng = np.random.default_rng(3)
    obs, infos = env.reset()
    checked = 0
    while env.agents and checked < 200:
        for a, o in obs.items():
            t = infos[a]["tokens"]
            k, v, p = hil_sim.CORE_DIM, hil_sim.K_VEH * hil_sim.VEH_DIM, hil_sim.P_PED * hil_sim.PED_DIM
            assert np.array_equal(t["ego"], np.concatenate([o[:k], o[k + v + p:]]))
            assert np.array_equal(t["veh"].reshape(-1), o[k:k + v])
            assert np.array_equal(t["ped"].reshape(-1), o[k + v:k + v + p])
            present = o[k:k + v].reshape(hil_sim.K_VEH, hil_sim.VEH_DIM)[:, 0] > 0.5
            assert t["mask"][1:1 + hil_sim.K_VEH].astype(bool).tolist() == present.tolist()
            assert t["mask"][0] == int(infos[a]["active"])
            checked += 1
        obs, _, _, _, infos = env.step(gentle_actions(env, rng))
    assert checked > 20


def test_vector_env_plays_the_parallel_envs_episodes():
    n, cavs, seed = 3, 2, 70
    vec = hil_sim.vector_env(n, cavs=cavs, seed=seed)
    obs, info = vec.reset()
    assert obs.shape == (n, cavs, hil_sim.OBS_DIM)
    assert info["episode_seed"].tolist() == [70, 71, 72]
    # Environment 1 plays episode 71: the parallel env with seed 71 and the same actions gives
    # the same observations and rewards until its episode ends.
    par = hil_sim.parallel_env(cavs=cavs)
    pobs, _ = par.reset(seed=71)
    for a in par.agents:
        assert np.array_equal(pobs[a], obs[1, int(a[4:])])
    rng = np.random.default_rng(5)
    ended = 0
    for _ in range(400):
        acts = np.stack([[np.array([rng.uniform(-1, 1.5), rng.uniform(-0.03, 0.03)]) for _ in range(cavs)] for _ in range(n)]).astype(np.float32)
        if ended == 0:
            pacts = {a: acts[1, int(a[4:])] for a in par.agents}
            pobs, prew, pterm, ptrunc, _ = par.step(pacts)
        obs, rew, term, trunc, info = vec.step(acts)
        assert obs.shape == (n, cavs, hil_sim.OBS_DIM) and rew.shape == (n, cavs)
        assert not np.any(term & trunc)
        if ended == 0:
            src = info["final_obs"] if info["outcome"][1] is not None else obs
            for a in pobs:
                k = int(a[4:])
                assert np.array_equal(pobs[a], src[1, k]), a
                assert prew[a] == rew[1, k]
                assert pterm[a] == term[1, k] and ptrunc[a] == trunc[1, k]
            if info["outcome"][1] is not None:
                assert not par.agents
                ended = 1
                # The next seeds go out in order of resets: 73, 74, … to whichever ends first.
                assert info["episode_seed"][1] >= 73
                assert len(set(info["episode_seed"].tolist())) == n
        # Inactive slots carry zero observations.
        assert np.all(obs[~info["active"]] == 0)
    assert ended == 1


def test_the_gil_is_released_while_the_simulator_steps():
    # A second thread wakes every 0.5 ms and, holding the GIL, notes the time. While a native
    # call holds the GIL it cannot note any; with the GIL released it notes one every wake-up.
    vec = hil_sim.vector_env(4096, cavs=8, seed=1)
    vec.reset()
    acts = np.zeros(4096 * 8 * 2, dtype=np.float32)
    stamps, stop = [], threading.Event()

    def tick():
        while not stop.is_set():
            time.sleep(0.0005)
            stamps.append(time.perf_counter())

    t = threading.Thread(target=tick)
    t.start()
    windows = []
    try:
        for _ in range(5):
            a = time.perf_counter()
            vec._batch.native.step(acts)
            windows.append((a, time.perf_counter()))
    finally:
        stop.set()
        t.join()
    margin = 0.003
    inside = sum(1 for s in stamps for a, b in windows if a + margin < s < b - margin)
    long_enough = [b - a for a, b in windows if b - a > 4 * margin]
    assert long_enough, f"the native steps took {[round(b - a, 4) for a, b in windows]} s: too short to tell"
    assert inside >= 3, (inside, [round(b - a, 4) for a, b in windows])


JAMMED = {"traffic": {"warmup_s": 200.0, "major_rate_vph": 900, "minor_rate_vph": 600, "non_yield_fraction": 1.0}}


def test_an_episode_over_at_reset_ends_at_the_first_step():
    # cross4, 3 CAVs, seed 2913: background drivers collide in the warm-up just as cav_0 reaches
    # the RSU's frame. reset() gives cav_0 its observation; the first step ends the episode.
    env = hil_sim.parallel_env(cavs=3)
    obs, infos = env.reset(seed=2913)
    assert env.agents == ["cav_0"] and np.any(obs["cav_0"] != 0)
    obs, rew, term, trunc, infos = env.step({"cav_0": np.zeros(2, dtype=np.float32)})
    # Not cav_0's doing: a truncation.
    assert term == {"cav_0": False} and trunc == {"cav_0": True}
    assert infos["cav_0"]["outcome"] == "ended_by_collision" and env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"cav_0": np.zeros(2, dtype=np.float32)})
    # A jammed junction where the episode is over before the CAV is in the frame: the parallel
    # env has no agents; the Gymnasium env gives a zero observation and ends at the first step.
    par = hil_sim.parallel_env(cavs=1, config=JAMMED)
    par.reset(seed=1)
    assert par.agents == []
    g = hil_sim.gym_env(config=JAMMED)
    o, info = g.reset(seed=1)
    assert not np.any(o) and info["active"] is False
    o, r, term, trunc, info = g.step(np.zeros(2, dtype=np.float32))
    assert (term or trunc) and r == 0.0 and info["outcome"].startswith("ended_by_")
    assert info["outcome"] != "ended_by_None"
    with pytest.raises(RuntimeError, match="reset"):
        g.step(np.zeros(2, dtype=np.float32))


def test_vector_env_runs_through_episodes_over_at_reset():
    v = hil_sim.vector_env(3, cavs=1, seed=1, config=JAMMED)
    v.reset()
    ends = 0
    for _ in range(30):
        obs, rew, term, trunc, info = v.step(np.zeros((3, 1, 2), dtype=np.float32))
        ends += sum(o is not None for o in info["outcome"])
        assert np.all(np.isfinite(obs))
    assert ends > 0
