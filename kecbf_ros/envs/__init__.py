"""Gymnasium environments of kecbf_ros, registered on import:

    import gymnasium, kecbf_ros.envs
    env = gymnasium.make("kecbf/PandaReach-v0", filter="agnostic", k_max=1.0, gamma=10.0)
    env = gymnasium.make("kecbf/Reach-v0", robot="ur5")

docs/learning.md holds the spaces, the ``info`` keys and the options."""

from gymnasium.envs.registration import register, registry

from kecbf_ros.envs.reach import ReachEnv

__all__ = ["ReachEnv"]

for env_id, kwargs in (("kecbf/PandaReach-v0", {"robot": "panda"}), ("kecbf/Reach-v0", {})):
    if env_id not in registry:  # importing twice (a subprocess of AsyncVectorEnv) is fine
        register(id=env_id, entry_point="kecbf_ros.envs.reach:ReachEnv", kwargs=kwargs)
