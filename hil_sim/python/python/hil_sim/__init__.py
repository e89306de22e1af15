"""hil_sim: the rsu-twin intersection simulator as Python environments.

- ``parallel_env(map, cavs, seed, config)``: a PettingZoo ``ParallelEnv``, one agent per CAV.
- ``gym_env(map, seed, config)``: a Gymnasium ``Env`` with one CAV.
- ``vector_env(n, map, cavs, seed, config)``: ``n`` episodes stepped in one call, numpy in and out.

Observations are the RSU's own (``runtime::obs`` in the Rust workspace, built from the BEV frame
the deployed RSU would receive); actions are ``[acceleration m/s², steering rate rad/s]`` within
``ACTION_LOW`` … ``ACTION_HIGH``; rewards are the simulator's reward. ``reset(seed=s)`` plays the
scenario of ``hil-sim episodes --seed s`` (its traffic, pedestrians and CAV routes).
"""

from ._hil_sim import (
    ACTION_HIGH,
    ACTION_LOW,
    CLIP,
    CORE_DIM,
    EGO_DIM,
    K_VEH,
    LAYOUT_DESCRIPTION,
    LAYOUT_HASH,
    LAYOUT_VERSION,
    MAX_CAVS,
    N_TOKENS,
    OBS_DIM,
    P_PED,
    PED_DIM,
    VEH_DIM,
    __version__,
)
from .envs import HilSimGymEnv, HilSimParallelEnv, HilSimVectorEnv


def parallel_env(map="cross4", cavs=3, seed=1, config=None, tokens=False):
    """A PettingZoo ParallelEnv with ``cavs`` CAVs (agents ``cav_0`` …) on ``map``."""
    return HilSimParallelEnv(map=map, cavs=cavs, seed=seed, config=config, tokens=tokens)


def gym_env(map="cross4", seed=1, config=None, tokens=False):
    """A Gymnasium Env with one CAV on ``map``."""
    return HilSimGymEnv(map=map, seed=seed, config=config, tokens=tokens)


def vector_env(n, map="cross4", cavs=1, seed=1, config=None):
    """``n`` environments of ``cavs`` CAV slots each, stepped together (auto-reset)."""
    return HilSimVectorEnv(n=n, map=map, cavs=cavs, seed=seed, config=config)


__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "CLIP",
    "CORE_DIM",
    "EGO_DIM",
    "K_VEH",
    "LAYOUT_DESCRIPTION",
    "LAYOUT_HASH",
    "LAYOUT_VERSION",
    "MAX_CAVS",
    "N_TOKENS",
    "OBS_DIM",
    "P_PED",
    "PED_DIM",
    "VEH_DIM",
    "HilSimGymEnv",
    "HilSimParallelEnv",
    "HilSimVectorEnv",
    "gym_env",
    "parallel_env",
    "vector_env",
    "__version__",
]
