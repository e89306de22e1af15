"""Stable-Baselines3 PPO on hil_sim's single-CAV Gymnasium env: an outside check of our trainer.

SB3's PPO with its defaults: n_steps 2048 (per env), batch_size 64, n_epochs 10, learning rate
3e-4 (constant), gamma 0.99, GAE lambda 0.95, clip range 0.2, ent_coef 0, vf_coef 0.5,
max_grad_norm 0.5, advantages normalised per minibatch, no observation or reward normalisation.
PPO trains in whole rollouts (n_steps x n_envs), so --timesteps 300000 runs 301056 timesteps;
the output gives the real count. The policy is "MlpPolicy", which in the installed SB3 (2.9.2;
checked in stable_baselines3/common/policies.py, ActorCriticPolicy) is: a FlattenExtractor
(identity on our (OBS_DIM,) = (123,) vector) shared by two separate MLPs, pi = [64, 64] and
vf = [64, 64], Tanh activations, orthogonal initialisation (gain sqrt(2) for
the hidden layers, 0.01 for the action mean, 1 for the value), and a state-independent
log-std (initialised to 0) for a diagonal Gaussian over the action; no tanh squashing: sampled
actions are clipped to the action box before they reach the env.

The env is ``hil_sim.gym_env(map, seed=TRAIN_SEED0)`` with the default config (traffic on),
wrapped in gymnasium's ``RescaleAction`` to [-1, 1] on both axes: the native box is
[-6, 3] m/s² x [-0.6, 0.6] rad/s, and SB3's docs ("Tips and Tricks", and its env checker) ask
for a normalised, symmetric action box, since the Gaussian starts at mean 0, std 1 and
its samples are clipped to the box. SB3's ``Monitor`` records episode returns for its logger.

Seeds: the hil_sim episode seed decides the traffic, pedestrians and CAV route. Training plays
episodes 100001, 100002, … (env i of --n-envs k plays 100001+i, 100001+i+k, …); evaluation plays
1..N, so the two never share an episode. SB3 passes its own seed (+ env index) to the first
``reset`` of each training env, which would play evaluation episode 1: ``EpisodeSeeds`` below
replaces whatever seed reset() is given with the training sequence.

Evaluation: the deterministic policy (``model.predict(obs, deterministic=True)``, the Gaussian's
mean, clipped to [-1, 1]) on a fresh env, seeds 1..--eval-episodes, before training and then
every --eval-every timesteps (checked when a rollout starts, i.e. right after a PPO update, so
``timesteps`` is what the evaluated policy was trained on); one JSON line each. After training,
seeds 1..--final-episodes, with a Wilson 95 % interval on the success rate; one JSON line with
"final": true. An episode's outcome is ``info["outcome"]`` on its last step (success,
collision, off_road, timeout; anything else, such as ended_by_<x>, counts as "other"); all
but success are failures. ``wall_s`` is wall-clock seconds of training alone (evaluations
excluded).
"""

import argparse
import json
import math
import platform
import time

import gymnasium
import numpy as np
import torch
from gymnasium.wrappers import RescaleAction

import hil_sim
import stable_baselines3 as sb3
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

TRAIN_SEED0 = 100001
KINDS = ("success", "collision", "off_road", "timeout")


class EpisodeSeeds(gymnasium.Wrapper):
    """Plays episodes ``first``, ``first + stride``, … whatever seed ``reset`` is passed."""

    def __init__(self, env, first, stride):
        super().__init__(env)
        self._next, self._stride = first, stride

    def reset(self, *, seed=None, options=None):
        s, self._next = self._next, self._next + self._stride
        return self.env.reset(seed=s, options=options)


def make_env(map_name, seed=None):
    """The env as the policy sees it: actions in [-1, 1]², mapped onto the native box."""
    env = hil_sim.gym_env(map=map_name, seed=1 if seed is None else seed)
    # float32 bounds: from Python floats gymnasium makes float64 ones and warns on the cast.
    one = np.ones(env.action_space.shape, dtype=np.float32)
    return RescaleAction(env, min_action=-one, max_action=one)


def wilson(k, n, z=1.959963984540054):
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return [max(0.0, c - h), min(1.0, c + h)]


def evaluate(model, map_name, episodes):
    """Deterministic policy on seeds 1..episodes: success rate, counts by outcome, mean return."""
    env = make_env(map_name)
    counts = dict.fromkeys(KINDS, 0)
    other, returns = {}, []
    for s in range(1, episodes + 1):
        obs, _ = env.reset(seed=s)
        total, done, info = 0.0, False, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, info = env.step(action)
            total += float(r)
            done = term or trunc
        outcome = info.get("outcome", "missing")
        if outcome in counts:
            counts[outcome] += 1
        else:
            other[outcome] = other.get(outcome, 0) + 1
        returns.append(total)
    env.close()
    return {
        "success_rate": counts["success"] / episodes,
        "successes": counts["success"],
        "episodes": episodes,
        "collisions": counts["collision"],
        "off_road": counts["off_road"],
        "timeouts": counts["timeout"],
        "other": sum(other.values()),
        "other_kinds": other,
        "mean_episode_reward": float(np.mean(returns)),
    }


class EvalCallback(BaseCallback):
    """Evaluates before training and after each update that crosses a multiple of ``every``."""

    def __init__(self, map_name, every, episodes, write):
        super().__init__()
        self.map_name, self.every, self.episodes, self.write = map_name, every, episodes, write
        self.next_eval = 0
        self.t0 = None
        self.eval_s = 0.0

    def train_wall_s(self):
        return time.perf_counter() - self.t0 - self.eval_s

    def _maybe_eval(self):
        if self.num_timesteps < self.next_eval:
            return
        t = time.perf_counter()
        row = {"timesteps": int(self.num_timesteps), **evaluate(self.model, self.map_name, self.episodes)}
        self.eval_s += time.perf_counter() - t
        row["wall_s"] = round(self.train_wall_s(), 3)
        self.write(row)
        while self.next_eval <= self.num_timesteps:
            self.next_eval += self.every

    def _on_training_start(self):
        self.t0 = time.perf_counter()
        self._maybe_eval()

    def _on_rollout_start(self):
        self._maybe_eval()

    def _on_step(self):
        return True

    def _on_training_end(self):
        self._maybe_eval()


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--timesteps", type=int, default=300_000)
    p.add_argument("--seed", type=int, default=1, help="SB3 seed (torch, numpy, action sampling)")
    p.add_argument("--eval-every", type=int, default=20_480)
    p.add_argument("--eval-episodes", type=int, default=100, help="evaluation seeds 1..N")
    p.add_argument("--final-episodes", type=int, default=1000, help="final evaluation seeds 1..N")
    p.add_argument("--out", help="JSON lines file (evaluations, then the final line)")
    p.add_argument("--n-envs", type=int, default=1, help="training envs in one DummyVecEnv")
    p.add_argument("--map", default="cross4")
    p.add_argument("--verbose", type=int, default=0, help="SB3's logger (1: a table per rollout)")
    args = p.parse_args()
    if args.eval_every < 1 or args.eval_episodes < 1 or args.final_episodes < 1 or args.n_envs < 1:
        p.error("--eval-every, --eval-episodes, --final-episodes and --n-envs must be >= 1")

    torch.set_num_threads(1)
    out = open(args.out, "w", encoding="utf-8") if args.out else None

    def write(row):
        line = json.dumps(row)
        print(line, flush=True)
        if out:
            out.write(line + "\n")
            out.flush()

    k = args.n_envs

    def factory(i):
        return lambda: Monitor(EpisodeSeeds(make_env(args.map, TRAIN_SEED0 + i), TRAIN_SEED0 + i, k))

    venv = DummyVecEnv([factory(i) for i in range(k)])
    model = PPO(
        "MlpPolicy", venv, n_steps=2048, batch_size=64, n_epochs=10, learning_rate=3e-4, gamma=0.99,
        gae_lambda=0.95, clip_range=0.2, seed=args.seed, device="cpu", verbose=args.verbose,
    )
    cb = EvalCallback(args.map, args.eval_every, args.eval_episodes, write)
    model.learn(total_timesteps=args.timesteps, callback=cb)
    train_s = cb.train_wall_s()

    t = time.perf_counter()
    final = evaluate(model, args.map, args.final_episodes)
    final_eval_s = time.perf_counter() - t
    row = {
        "final": True,
        "timesteps": int(model.num_timesteps),
        **final,
        "success_wilson95": [round(x, 4) for x in wilson(final["successes"], final["episodes"])],
        "train_wall_s": round(train_s, 3),
        "eval_wall_s": round(cb.eval_s + final_eval_s, 3),
        "sb3_seed": args.seed,
        "train_seed0": TRAIN_SEED0,
        "n_envs": k,
        "map": args.map,
        "versions": {
            "stable_baselines3": sb3.__version__,
            "torch": torch.__version__,
            "gymnasium": gymnasium.__version__,
            "numpy": np.__version__,
            "hil_sim": hil_sim.__version__,
            "python": platform.python_version(),
        },
    }
    write(row)
    lo, hi = row["success_wilson95"]
    print(
        f"final: {final['successes']}/{final['episodes']} success = {final['success_rate']:.3f} "
        f"(Wilson 95% {lo:.3f}-{hi:.3f}); collision {final['collisions']}, off_road {final['off_road']}, "
        f"timeout {final['timeouts']}, other {final['other']}; {row['timesteps']} timesteps, "
        f"training {train_s:.1f} s, SB3 seed {args.seed}; sb3 {sb3.__version__}, torch {torch.__version__}, "
        f"gymnasium {gymnasium.__version__}, python {platform.python_version()}"
    )
    if out:
        out.close()


if __name__ == "__main__":
    main()
