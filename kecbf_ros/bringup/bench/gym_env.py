"""``kecbf bench --env``: environment steps per second of ``kecbf/PandaReach-v0`` (the
filter in the loop, each step ``frame_skip`` control periods), one environment in this
process and ``gymnasium.vector.AsyncVectorEnv`` with one environment per core. Random
actions at two scales: small ones the filter lets pass (the inactive step), and large
ones it shapes about half the time (the active step, as in exploration)."""

import os
import time
from functools import partial

import numpy as np

# fractions of the torque box: the filter (K_max 1 J) inactive; active about half the steps
ACTION_SCALES = {"inactive": 0.05, "active": 0.3}


def _make(kwargs: dict):
    import gymnasium

    # "module:id": the module registers the id in a spawned process too
    return gymnasium.make("kecbf_ros.envs:kecbf/PandaReach-v0", **kwargs)


def _one_env(steps: int, scale: float, kwargs: dict) -> tuple[float, float, int]:
    """(steps per second, the filter's active share, frame_skip) of one env."""
    rng = np.random.default_rng(0)
    env = _make(kwargs)
    env.reset(seed=0)
    active, start = 0, time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(
            scale * rng.uniform(-1, 1, env.action_space.shape))
        active += info["status"] == "active"
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    frame_skip = env.unwrapped.frame_skip
    env.close()
    return rate, active / steps, frame_skip


def _vector(steps: int, scale: float, envs: int, kwargs: dict) -> float:
    """Steps per second, summed over ``envs`` envs in an AsyncVectorEnv."""
    import gymnasium

    rng = np.random.default_rng(0)
    # spawned, not forked: Pinocchio's and MuJoCo's threads do not survive a fork
    vector = gymnasium.vector.AsyncVectorEnv([partial(_make, kwargs)] * envs,
                                             context="spawn")
    vector.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):  # the vector resets its finished envs itself
        vector.step(scale * rng.uniform(-1, 1, vector.action_space.shape))
    rate = steps * envs / (time.perf_counter() - start)
    vector.close()
    return rate


def env_throughput(steps: int, envs: int | None = None, **kwargs) -> dict:
    """``steps`` environment steps of each action scale on one env and on ``envs`` (default:
    the cores) in an AsyncVectorEnv: steps per second [1/s], the filter's active share."""
    envs = envs or os.cpu_count() or 1
    result = {"steps": steps, "vector_envs": envs}
    for name, scale in ACTION_SCALES.items():
        one, active, frame_skip = _one_env(steps, scale, kwargs)
        many = _vector(steps, scale, envs, kwargs)
        result["frame_skip"] = frame_skip
        result[name] = {"action_scale": scale, "active_share": round(active, 3),
                        "one_env_steps_per_s": round(one, 1),
                        "control_periods_per_s": round(one * frame_skip, 1),
                        "vector_steps_per_s": round(many, 1),
                        "vector_speedup": round(many / one, 2)}
    return result
