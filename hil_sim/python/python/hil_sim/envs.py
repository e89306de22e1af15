"""The environments over the native batch (``hil_sim._hil_sim.Envs``).

Episode rules, shared by all three:

- A CAV is an agent from the step the RSU's frame first holds it (it has spawned and its V2I
  report has arrived) until it has left the junction area (terminated, outcome ``success``) or
  the episode ends. The episode ends on a collision, a CAV off the road, or a CAV out of time.
  The CAVs that collided or left the road are terminated; every other agent is truncated (the
  end was not its doing: a time limit, or another road user's failure), as our trainer
  bootstraps them. When every CAV of the episode is through, the last one's termination ends it.
- Rewards are the simulator's (``hil_sim::reward``), except that running out of time is not
  charged its penalty: it is a truncation (``Env::set_time_limit_penalty``). An agent's first
  reward comes with the step after the one it appeared on (it took no action before).
- Between CAVs (one through, the next not yet in the frame) the simulator runs on by itself, so
  some agent is present at every step until the episode ends.
- An action is ``[acceleration m/s², steering rate rad/s]``. It is sent to the CAV over the
  simulated V2I downlink (50 ms at the default), as the RSU's commands are. Actions outside the
  box are clipped to it (the deployed policy's tanh head cannot leave it); a non-finite action,
  a wrong shape or an unknown agent is a ``ValueError``.
- Seeds: ``reset(seed=s)`` plays episode ``s``; ``reset()`` plays the next one (``s + 1``, …;
  the constructor's ``seed`` before any). Episode ``s`` has the scenario of ``hil-sim episodes
  --seed s`` (its traffic, pedestrians, parked cars, CAV routes and spawn times; the BEV's noise
  draws differ, since the runner draws a frame from the first step on).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from . import _hil_sim as _native


def config_text(config):
    """The JSON text for the native side: ``None``, a dict, a JSON string or a file path."""
    if config is None:
        return None
    if isinstance(config, Mapping):
        try:
            return json.dumps(dict(config), default=_json_scalar)
        except (TypeError, ValueError) as e:
            raise ValueError(f"config: not expressible as JSON: {e}") from None
    if isinstance(config, os.PathLike):
        with open(config, encoding="utf-8-sig") as f:
            config = f.read()
    if isinstance(config, str):
        text = config.strip()
        if not text.startswith("{"):
            if text.startswith("["):
                raise ValueError("config: a JSON object of fields is needed, not an array")
            if os.path.exists(config):
                with open(config, encoding="utf-8-sig") as f:
                    return config_text(f.read())
            raise ValueError(f"config: neither a JSON object nor an existing file: {config[:60]!r}")
        return text
    raise ValueError(f"config: a dict, a JSON object string or a file path is needed, not {type(config).__name__}")


def _json_scalar(x):
    """numpy scalars (``np.float64(0.1)``, ``np.int64(3)``) as the numbers they hold."""
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not a JSON value")


def observation_space():
    """The observation's box: every slot of the layout lies in [-CLIP, CLIP]."""
    return spaces.Box(-_native.CLIP, _native.CLIP, shape=(_native.OBS_DIM,), dtype=np.float32)


def action_space():
    """The deployed action limits: acceleration (m/s²), steering rate (rad/s)."""
    return spaces.Box(
        np.array(_native.ACTION_LOW, dtype=np.float32),
        np.array(_native.ACTION_HIGH, dtype=np.float32),
        dtype=np.float32,
    )


def token_spaces():
    """The attention tokens' spaces (``info["tokens"]`` with ``tokens=True``)."""
    c = _native.CLIP
    return spaces.Dict(
        {
            "ego": spaces.Box(-c, c, shape=(_native.EGO_DIM,), dtype=np.float32),
            "veh": spaces.Box(-c, c, shape=(_native.K_VEH, _native.VEH_DIM), dtype=np.float32),
            "ped": spaces.Box(-c, c, shape=(_native.P_PED, _native.PED_DIM), dtype=np.float32),
            "mask": spaces.MultiBinary(_native.N_TOKENS),
        }
    )


_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))
_LOW64 = np.array(_native.ACTION_LOW, dtype=np.float64)
_HIGH64 = np.array(_native.ACTION_HIGH, dtype=np.float64)


def checked_action(action, who):
    """``action`` as float32 ``(2,)`` (the native step clips it to the box); ``ValueError``
    naming ``who``."""
    try:
        a = np.asarray(action, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{who}: the action is not a pair of numbers: {e}") from None
    if a.shape != (2,):
        raise ValueError(
            f"{who}: the action has shape {a.shape}, needs (2,): [acceleration m/s², steering rate rad/s]"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{who}: the action is not finite: {a.tolist()}")
    return a


class _Batch:
    """``n`` native environments and the arrays their steps are read into."""

    def __init__(self, n, map, cavs, config):
        if isinstance(cavs, bool) or not isinstance(cavs, (int, np.integer)) or not 1 <= cavs <= _native.MAX_CAVS:
            raise ValueError(f"cavs = {cavs!r}: must be an integer from 1 to {_native.MAX_CAVS}")
        if not isinstance(map, str):
            raise ValueError(f"map = {map!r}: a name (cross4, skew) or PATH.net.xml:JUNCTION_ID is needed")
        self.native = _native.Envs(map, int(cavs), int(n), config_text(config))
        self.n, self.cavs = int(n), int(cavs)
        slots = self.n * self.cavs
        self.obs = np.zeros((slots, _native.OBS_DIM), dtype=np.float32)
        self.rewards = np.zeros(slots, dtype=np.float32)
        self.active = np.zeros(slots, dtype=np.uint8)
        self.done = np.zeros(self.n, dtype=np.uint8)
        self.through = np.zeros(slots, dtype=np.uint8)
        self._tokens = None

    def read(self):
        self.native.read(self.obs, self.rewards, self.active, self.done)

    def tokens(self):
        if self._tokens is None:
            slots = self.n * self.cavs
            self._tokens = (
                np.zeros((slots, _native.EGO_DIM), dtype=np.float32),
                np.zeros((slots, _native.K_VEH, _native.VEH_DIM), dtype=np.float32),
                np.zeros((slots, _native.P_PED, _native.PED_DIM), dtype=np.float32),
                np.zeros((slots, _native.N_TOKENS), dtype=np.uint8),
            )
        self.native.read_tokens(*self._tokens)
        return self._tokens


def _agent_info(role, active, t, tokens=None, n=0):
    """An agent's step info: its role, whether the frame holds it, the time, and its tokens."""
    info = {"role": role, "active": bool(active), "t": t}
    if tokens is not None:
        info["tokens"] = _tokens_of(tokens, n)
    return info


def _tokens_of(tokens, n):
    ego, veh, ped, mask = tokens
    return {"ego": ego[n].copy(), "veh": veh[n].copy(), "ped": ped[n].copy(), "mask": mask[n].astype(np.int8)}


def _seed_of(seed, who="seed"):
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not 0 <= seed < 2**64:
        raise ValueError(f"{who} = {seed!r}: must be an integer from 0 to 2**64 - 1")
    return int(seed)


def _cav_outcome(state, episode_outcome):
    """One CAV's outcome from its native state tuple and the episode's."""
    _role, _on_map, through, with_kind, _with_cav, off_road, out_of_time = state
    if through:
        return "success"
    if with_kind is not None:
        return "collision"
    if off_road:
        return "off_road"
    if out_of_time:
        return "timeout"
    # The episode ended for another CAV's sake (or the scenario's horizon).
    return f"ended_by_{episode_outcome}"


class HilSimParallelEnv(ParallelEnv):
    """PettingZoo ParallelEnv: agents ``cav_0`` … ``cav_{cavs-1}`` (module docs for the rules).

    ``infos[agent]`` holds ``role`` (left / straight / right), ``active`` (False on the rare
    step the RSU's frame lacks it: its observation is then zeros), ``t`` (simulated s), and on
    its last step ``outcome`` (``success``, ``collision``, ``off_road``, ``timeout``, or
    ``ended_by_<episode outcome>`` when another CAV ended the episode) with, after a collision,
    ``collided_with`` (``cav``, ``car``, ``truck``, ``bicycle``, ``pedestrian``) and
    ``collided_with_agent`` when the other party is a CAV. With ``tokens=True`` it also holds
    ``tokens``: the attention branch's input (``ego``, ``veh``, ``ped``, ``mask``; see
    ``token_spaces()``).
    """

    metadata = {"name": "hil_sim_parallel_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, map="cross4", cavs=3, seed=1, config=None, tokens=False):
        super().__init__()
        self._batch = _Batch(1, map, cavs, config)
        self._next_seed = _seed_of(seed)
        self._tokens = bool(tokens)
        self.possible_agents = [f"cav_{n}" for n in range(self._batch.cavs)]
        self._index = {a: n for n, a in enumerate(self.possible_agents)}
        self._obs_spaces = {a: observation_space() for a in self.possible_agents}
        self._act_spaces = {a: action_space() for a in self.possible_agents}
        self.agents = []
        self._gone = set()
        self.episode_seed = None
        self.render_mode = None

    def observation_space(self, agent):
        return self._obs_spaces[self._known(agent)]

    def action_space(self, agent):
        return self._act_spaces[self._known(agent)]

    def _known(self, agent):
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}: the agents are {self.possible_agents}")
        return agent

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._next_seed = _seed_of(seed)
        self.episode_seed = self._next_seed
        self._next_seed = (self._next_seed + 1) % 2**64
        b = self._batch
        b.native.reset(0, self.episode_seed)
        b.read()
        self._gone = set()
        self.agents = [a for n, a in enumerate(self.possible_agents) if b.active[n]]
        states = b.native.cav_states(0)
        t = b.native.time(0)
        obs = {a: b.obs[self._index[a]].copy() for a in self.agents}
        tokens = b.tokens() if self._tokens else None
        infos = {}
        for a in self.agents:
            n = self._index[a]
            infos[a] = _agent_info(states[n][0], b.active[n], t, tokens, n)
        return obs, infos

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("step() after the episode ended: call reset() first")
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions: a dict of agent → action is needed, not {type(actions).__name__}")
        b = self._batch
        live = self.agents
        a = np.zeros((b.cavs, 2), dtype=np.float32)
        with np.errstate(over="ignore"):  # a float64 beyond float32's range: clipped below
            for agent, act in actions.items():
                n = self._index.get(agent)
                if n is None:
                    raise ValueError(f"unknown agent {agent!r}: the agents are {self.possible_agents}")
                if agent not in live:
                    raise ValueError(f"{agent} is not driving now (agents now: {self.agents})")
                if getattr(act, "shape", None) == (2,) and getattr(act, "dtype", None) in _FLOATS:
                    a[n] = act
                else:
                    a[n] = checked_action(act, agent)
        if len(actions) != len(live):
            missing = [x for x in live if x not in actions]
            raise ValueError(f"actions missing for {missing}: every agent in env.agents needs one")
        # The native step refuses a non-finite action before stepping anything, and clips the
        # others to the box.
        try:
            b.native.step(a.reshape(-1))
        except ValueError:
            # A non-finite action, or a finite float64 beyond float32's range (inf once cast):
            # name the first, or clip the second in float64 and step.
            for agent, act in actions.items():
                v = np.asarray(act, dtype=np.float64)
                if not np.all(np.isfinite(v)):
                    raise ValueError(f"{agent}: the action is not finite: {v.tolist()}") from None
                a[self._index[agent]] = np.clip(v, _LOW64, _HIGH64)
            b.native.step(a.reshape(-1))
        b.read()
        ended = bool(b.done[0])
        outcome = b.native.outcome(0)
        states = b.native.cav_states(0)
        t = b.native.time(0)
        tokens = b.tokens() if self._tokens else None
        # This step's agents: the live ones and any the frame holds for the first time (unless
        # the episode ended with this step: a CAV that arrives as it ends never was an agent).
        active = b.active.tolist()
        new = [] if ended else [
            x for n, x in enumerate(self.possible_agents) if active[n] and x not in live and x not in self._gone
        ]
        step_agents = live + new
        all_obs, all_rewards = b.obs.copy(), b.rewards.tolist()
        obs, rewards, terms, truncs, infos = {}, {}, {}, {}, {}
        for agent in step_agents:
            n = self._index[agent]
            state = states[n]
            # Terminal: through, collided or off the road (its own end); the others an episode
            # end cuts off.
            term = state[2] or state[3] is not None or state[5]
            trunc = ended and not term
            obs[agent] = all_obs[n]
            # A new agent took no action yet: the step it appears on pays it nothing.
            rewards[agent] = 0.0 if agent in new else all_rewards[n]
            terms[agent], truncs[agent] = term, trunc
            info = _agent_info(state[0], active[n], t, tokens, n)
            if term or trunc:
                info["outcome"] = _cav_outcome(state, outcome)
                if state[3] is not None:
                    info["collided_with"] = state[3]
                    if state[4] is not None:
                        info["collided_with_agent"] = self.possible_agents[state[4]]
                self._gone.add(agent)
            infos[agent] = info
        self.agents = [x for x in step_agents if not (terms[x] or truncs[x])]
        return obs, rewards, terms, truncs, infos

    def render(self):
        return None

    def close(self):
        pass

    def state(self):
        raise NotImplementedError("a global state is not offered; each agent's observation is the RSU's view of it")


class HilSimGymEnv(gymnasium.Env):
    """Gymnasium Env with one CAV (the parallel env's rules with ``cavs=1``).

    ``info`` holds ``role``, ``t`` and, on the last step, ``outcome`` (and ``collided_with``),
    and ``tokens`` with ``tokens=True``.
    """

    metadata = {"render_modes": []}

    def __init__(self, map="cross4", seed=1, config=None, tokens=False):
        super().__init__()
        self._env = HilSimParallelEnv(map=map, cavs=1, seed=seed, config=config, tokens=tokens)
        self.observation_space = observation_space()
        self.action_space = action_space()
        self._agent = "cav_0"
        self._no_start = False

    @property
    def episode_seed(self):
        return self._env.episode_seed

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        obs, infos = self._env.reset(seed=seed, options=options)
        self._no_start = self._agent not in obs
        if self._no_start:
            # Background drivers collided before the CAV reached the RSU's frame: the episode is
            # over before it began. A zero observation; the first step ends it.
            b = self._env._batch
            info = _agent_info(b.native.cav_states(0)[0][0], False, b.native.time(0))
            return np.zeros(_native.OBS_DIM, dtype=np.float32), info
        return obs[self._agent], infos[self._agent]

    def step(self, action):
        if self._no_start:
            checked_action(action, self._agent)
            self._no_start = False
            b = self._env._batch
            outcome = b.native.outcome(0)
            info = _agent_info(b.native.cav_states(0)[0][0], False, b.native.time(0))
            info["outcome"] = f"ended_by_{outcome}"
            # Not the CAV's doing: a truncation.
            return np.zeros(_native.OBS_DIM, dtype=np.float32), 0.0, False, True, info
        obs, rew, term, trunc, infos = self._env.step({self._agent: action})
        a = self._agent
        return obs[a], rew[a], bool(term[a]), bool(trunc[a]), infos[a]


class HilSimVectorEnv:
    """``n`` episodes of ``cavs`` CAV slots each, stepped in one native call (no Python loop per
    vehicle), with automatic reset.

    Arrays are ``(n, cavs, …)``. ``step(actions (n, cavs, 2))`` returns ``obs (n, cavs, OBS_DIM)``,
    ``rewards (n, cavs)``, ``terminations (n, cavs)``, ``truncations (n, cavs)`` and ``infos``:
    ``active (n, cavs)`` (which slots are agents now: the others' observations are zeros and
    their actions are ignored), ``outcome`` (a list: the episode outcome of each environment that
    ended this step, else None), ``final_obs (n, cavs, OBS_DIM)`` (the ended episodes' last
    observations) and ``episode_seed (n,)``. An environment whose episode ended is reset in the
    same call with the next seed (``seed``, ``seed + 1``, … in order of resets), so the returned
    ``obs`` of that row is the new episode's first. A slot terminates on the step its CAV is
    through, or collides or leaves the road; the other slots still driving when an episode ends
    are truncated. A slot's reward is 0 on the step its CAV appears and whenever it is not an
    agent. ``step`` before ``reset`` is a ``RuntimeError``.
    """

    def __init__(self, n, map="cross4", cavs=1, seed=1, config=None):
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n = {n!r}: at least one environment is needed")
        self._batch = _Batch(int(n), map, cavs, config)
        self.n, self.cavs = self._batch.n, self._batch.cavs
        self._next_seed = _seed_of(seed)
        self.single_observation_space = observation_space()
        self.single_action_space = action_space()
        self.episode_seed = np.zeros(self.n, dtype=np.uint64)
        self._driving = np.zeros((self.n, self.cavs), dtype=bool)
        self._started = False

    def _reset_env(self, e):
        seed = self._next_seed
        self._next_seed = (self._next_seed + 1) % 2**64
        self.episode_seed[e] = seed
        self._batch.native.reset(e, seed)

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._next_seed = _seed_of(seed)
        for e in range(self.n):
            self._reset_env(e)
        b = self._batch
        b.read()
        active = b.active.reshape(self.n, self.cavs).astype(bool)
        self._driving = active.copy()
        self._started = True
        return b.obs.reshape(self.n, self.cavs, -1).copy(), {"active": active, "episode_seed": self.episode_seed.copy()}

    def step(self, actions):
        if not self._started:
            raise RuntimeError("step() before reset(): call reset() first")
        a64 = np.asarray(actions, dtype=np.float64)
        if a64.shape != (self.n, self.cavs, 2):
            raise ValueError(f"actions: shape {a64.shape}, needs ({self.n}, {self.cavs}, 2)")
        b = self._batch
        # The native step refuses non-finite actions (naming environment and slot) and clips the
        # others to the box; float64 values beyond float32's range are clipped here first.
        with np.errstate(over="ignore"):
            a = np.ascontiguousarray(a64, dtype=np.float32)
        if not np.all(np.isfinite(a)) and np.all(np.isfinite(a64)):
            a = np.clip(a64, _LOW64, _HIGH64).astype(np.float32)
        b.native.step(a.reshape(-1))
        b.read()
        k = self.cavs
        obs = b.obs.reshape(self.n, k, -1).copy()
        rewards = b.rewards.reshape(self.n, k).copy()
        active = b.active.reshape(self.n, k).astype(bool)
        done = b.done.astype(bool)
        b.native.read_through(b.through)
        through = b.through.reshape(self.n, k).astype(bool)
        before = self._driving
        # A slot that drove and is now through terminates; one that appears now is an agent
        # from now on, unpaid for this step (it took no action), unless its episode ended now.
        new = active & ~before & ~through & ~done[:, None]
        rewards[new] = 0.0
        rewards[~(before | new)] = 0.0
        terms = before & through
        truncs = np.zeros_like(terms)
        driving = (before | new) & ~through
        outcomes = [None] * self.n
        final_obs = np.zeros_like(obs)
        for e in np.flatnonzero(done):
            outcomes[e] = b.native.outcome(int(e))
            states = b.native.cav_states(int(e))
            for n in np.flatnonzero(driving[e]):
                # Collided or off the road: its own end; the others are cut off.
                if states[n][3] is not None or states[n][5]:
                    terms[e, n] = True
                else:
                    truncs[e, n] = True
            final_obs[e] = obs[e]
            self._reset_env(int(e))
        if done.any():
            b.read()
            obs[done] = b.obs.reshape(self.n, k, -1)[done]
            active[done] = b.active.reshape(self.n, k)[done].astype(bool)
            driving[done] = active[done]
        self._driving = driving
        infos = {"active": active, "outcome": outcomes, "final_obs": final_obs, "episode_seed": self.episode_seed.copy()}
        return obs, rewards, terms, truncs, infos

    def close(self):
        pass
