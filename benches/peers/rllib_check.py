"""RLlib (Ray) takes hil_sim's PettingZoo ParallelEnv through its own wrapper: a smoke check.

``hil_sim.parallel_env(cavs=3)`` wrapped in ``ray.rllib.env.wrappers.pettingzoo_env.
ParallelPettingZooEnv``, registered with ``ray.tune.registry.register_env``, trained with PPO
(one policy shared by every CAV, ``policy_mapping_fn`` mapping each agent to it) on RLlib's new
API stack (RLModule + Learner, EnvRunner + ConnectorV2: the default of the installed Ray), with
``num_env_runners=0`` (sampling in the driver process), ``num_learners=0`` (learning there too)
and a tiny batch. Runs --iters ``algo.train()`` iterations, prints the env and agent steps
sampled and RLlib's episode return mean, and exits 0.

RLlib's wrapper, as installed (Ray 2.61.0, ray/rllib/env/wrappers/pettingzoo_env.py), does not
take a ParallelEnv whose agents join after ``reset()``, as ours do (a CAV becomes an agent when
the RSU's frame first holds it; at reset there is usually one of the three), though PettingZoo's
API allows it (``possible_agents`` is every agent that may appear, ``agents`` the current ones;
our env passes ``pettingzoo.test.parallel_api_test``). In ``ParallelPettingZooEnv.__init__``:

1. it calls ``par_env.reset()`` once and takes ``_agent_ids``, ``agents``, ``possible_agents``
   and the ``observation_space`` / ``action_space`` Dicts from the agents of that one reset,
   not from ``par_env.possible_agents``; so RLlib knows one CAV of three. With RLlib's env
   check on, ``build_algo()`` fails: "ValueError: The element returned by reset() has agent_ids
   that are not the names of the agents in the env. AgentIDs in this MultiAgentDict: ['cav_1']
   AgentIDs in this env: ['cav_0']" (the checker's ``reset(seed=42)`` starts with another
   CAV). With the check off, the first ``train()`` fails in the NormalizeAndClipActions
   connector: "KeyError: 'cav_2'" (no action space for an agent not seen at that first reset).
2. ``agents`` is never updated by ``reset()`` or ``step()``, yet RLlib's env checker compares
   each reset/step dict with ``env.agents``.
3. ``step()`` sets ``terminateds["__all__"] = all(terminateds.values())`` and the same for
   truncations, over this step's agents only. When an episode ends on the time limit in the
   step one CAV gets through, that CAV is terminated and the others truncated: neither
   "__all__" is True, RLlib steps on, and our env raises "step() after the episode ended".
   (By reading the code; not seen in these tiny runs.)

So ``HilSimPettingZooEnv`` below, a subclass of RLlib's wrapper, fixes those three on RLlib's
side and changes nothing else (observations, rewards, infos and actions pass through as the
wrapper passes them): spaces and ``possible_agents`` from the env's ``possible_agents``,
``agents`` kept as the env's, and "__all__" set when the env has no agents left (terminated if
every agent of the last step terminated, else truncated). ``--raw-wrapper`` runs RLlib's wrapper
unchanged, to see failure 1.
"""

import argparse
import json
import platform
import time

import gymnasium
import numpy as np
import pettingzoo
import torch

import hil_sim
import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    EPISODE_RETURN_MEAN,
    NUM_AGENT_STEPS_SAMPLED,
    NUM_AGENT_STEPS_SAMPLED_LIFETIME,
    NUM_ENV_STEPS_SAMPLED,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    NUM_EPISODES,
)
from ray.tune.registry import register_env

ENV_NAME = "hil_sim_cross4_pz"
POLICY = "shared"


class HilSimPettingZooEnv(ParallelPettingZooEnv):
    """RLlib's ParallelPettingZooEnv with its three gaps for agents that join mid-episode fixed
    (module docs): all possible agents known, ``agents`` tracked, "__all__" from the env."""

    def __init__(self, env):
        super().__init__(env)
        self.possible_agents = list(env.possible_agents)
        self._agent_ids = set(self.possible_agents)
        self.observation_spaces = {a: env.observation_space(a) for a in self.possible_agents}
        self.action_spaces = {a: env.action_space(a) for a in self.possible_agents}
        self.observation_space = gymnasium.spaces.Dict(self.observation_spaces)
        self.action_space = gymnasium.spaces.Dict(self.action_spaces)
        self.agents = list(env.agents)

    def reset(self, *, seed=None, options=None):
        out = super().reset(seed=seed, options=options)
        self.agents = list(self.par_env.agents)
        return out

    def step(self, action_dict):
        obs, rewards, terms, truncs, infos = super().step(action_dict)
        self.agents = list(self.par_env.agents)
        over = not self.agents
        every_term = all(v for k, v in terms.items() if k != "__all__")
        terms["__all__"] = over and every_term
        truncs["__all__"] = over and not every_term
        return obs, rewards, terms, truncs, infos


def env_creator(env_config):
    """RLlib calls this with its ``env_config`` (an EnvContext, a dict)."""
    par = hil_sim.parallel_env(
        map=env_config.get("map", "cross4"), cavs=env_config.get("cavs", 3), seed=env_config.get("seed", 100001)
    )
    return ParallelPettingZooEnv(par) if env_config.get("raw_wrapper") else HilSimPettingZooEnv(par)


def plain(x):
    """RLlib's result values (numpy scalars, nested dicts) as JSON numbers."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in sorted(x.items())}
    if x is None:
        return None
    v = float(x)
    return int(v) if v.is_integer() else v


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iters", type=int, default=2)
    p.add_argument("--cavs", type=int, default=3)
    p.add_argument("--train-batch", type=int, default=500, help="train_batch_size_per_learner (env steps)")
    p.add_argument("--minibatch", type=int, default=100)
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument(
        "--seed", type=int, default=100001,
        help="RLlib's seed (.debugging(seed=...)): torch/numpy, and the seed of the env runner's first "
        "reset, so hil_sim episodes SEED, SEED+1, ... are played (the default keeps off evaluation's 1..1000)",
    )
    p.add_argument("--raw-wrapper", action="store_true", help="RLlib's ParallelPettingZooEnv unchanged (fails)")
    args = p.parse_args()

    torch.set_num_threads(1)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=True)
    register_env(ENV_NAME, env_creator)

    config = (
        PPOConfig()
        .environment(
            ENV_NAME,
            env_config={"map": "cross4", "cavs": args.cavs, "seed": 100001, "raw_wrapper": args.raw_wrapper},
        )
        .framework("torch")
        .env_runners(num_env_runners=0, num_envs_per_env_runner=1, rollout_fragment_length="auto")
        .learners(num_learners=0)
        .multi_agent(policies={POLICY}, policy_mapping_fn=lambda agent_id, episode, **kw: POLICY)
        .training(
            train_batch_size_per_learner=args.train_batch,
            minibatch_size=args.minibatch,
            num_epochs=args.epochs,
        )
        .debugging(seed=args.seed)
    )
    print(
        "api stack: enable_rl_module_and_learner =", config.enable_rl_module_and_learner,
        ", enable_env_runner_and_connector_v2 =", config.enable_env_runner_and_connector_v2,
        flush=True,
    )
    algo = config.build_algo()
    t0 = time.perf_counter()
    for i in range(1, args.iters + 1):
        r = algo.train()
        er = r.get(ENV_RUNNER_RESULTS, {})
        agent_steps = plain(er.get(NUM_AGENT_STEPS_SAMPLED, {}))
        row = {
            "iter": i,
            "env_steps_sampled": plain(er.get(NUM_ENV_STEPS_SAMPLED)),
            "agent_steps_sampled": sum(agent_steps.values()),
            "agent_steps_sampled_by_agent": agent_steps,
            "env_steps_sampled_lifetime": plain(er.get(NUM_ENV_STEPS_SAMPLED_LIFETIME)),
            "agent_steps_sampled_lifetime": sum(plain(er.get(NUM_AGENT_STEPS_SAMPLED_LIFETIME, {})).values()),
            "episodes": plain(er.get(NUM_EPISODES)),
            # RLlib's multi-agent episode return: the sum over every agent of the episode.
            "episode_return_mean": plain(er.get(EPISODE_RETURN_MEAN)),
            "wall_s": round(time.perf_counter() - t0, 2),
        }
        print(json.dumps(row), flush=True)
    print(json.dumps({
        "versions": {
            "ray": ray.__version__, "torch": torch.__version__, "gymnasium": gymnasium.__version__,
            "pettingzoo": pettingzoo.__version__, "numpy": np.__version__, "hil_sim": hil_sim.__version__,
            "python": platform.python_version(),
        }
    }), flush=True)
    algo.stop()
    ray.shutdown()


if __name__ == "__main__":
    main()
