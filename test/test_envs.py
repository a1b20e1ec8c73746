"""The Gymnasium environment (kecbf_ros/envs): registered ids, Gymnasium's own checker,
the same robot as ``kecbf run --transport inprocess`` to the bit, episodes as bags the bag
tools read, refusals with the reason, the vectorised env, and a short training run whose
filtered episodes stay under K_max."""

import json
import subprocess
import sys
from functools import partial

import gymnasium
import numpy as np
import pytest

import kecbf_ros.envs  # noqa: F401 - registers the ids
from kecbf_ros.core.policy import ReachPolicy
from kecbf_ros.envs.reach import ReachEnv

KECBF = [sys.executable, "-m", "kecbf_ros.cli"]


def _kecbf(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run([*KECBF, *args], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def _policy(env: ReachEnv, seed: int, scale: float) -> ReachPolicy:
    """A policy of random weights (the arm moves, the filter acts at times)."""
    weights = np.random.default_rng(seed).normal(0.0, scale, ReachPolicy.size(env.dof))
    return ReachPolicy(tuple(env.model.joint_names), env.torque_scale, env.home,
                       env.frame_skip * env.period, weights)


def _rollout(env: ReachEnv, policy: ReachPolicy, seed: int, goal=None):
    observation, info = env.reset(seed=seed, options={"goal": goal} if goal is not None
                                  else None)
    observations, infos = [observation], [info]
    while True:
        observation, _, terminated, truncated, info = env.step(policy.action(observation))
        observations.append(observation)
        infos.append(info)
        if terminated or truncated:
            return np.array(observations), infos


def _joint_states(bag) -> list:
    from kecbf_ros.bags.bagfile import BagReader

    return [m for m in BagReader(bag).messages(["franka/joint_states"])]


def test_the_ids_are_registered_and_pass_gymnasiums_checker():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("kecbf/PandaReach-v0", episode_s=0.1)
    assert env.action_space.shape == (7,) and env.observation_space.shape == (17,)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()
    seen = gymnasium.make("kecbf/PandaReach-v0", episode_s=0.1, render_mode="rgb_array")
    seen.reset(seed=0)
    frame = seen.render()
    assert frame.shape == (360, 480, 3) and frame.std() > 0  # the arm, offscreen
    seen.close()
    other = gymnasium.make("kecbf/Reach-v0", robot="ur5", episode_s=0.05)
    observation, info = other.reset(seed=0)
    assert other.action_space.shape == (6,) and observation.shape == (15,)
    assert other.unwrapped.values["franka_sim"]["plant"] == "ideal"
    _, _, _, _, info = other.step(np.zeros(6))
    assert set(info) >= {"kinetic_energy", "k_max", "safety_power", "status", "torque",
                         "cost"}
    other.close()


def test_the_env_gives_the_inprocess_runners_joint_states_to_the_bit(tmp_path):
    """The same policy, as the env's actions and as the controller node's policy file in
    ``kecbf run --transport inprocess``: the same joint states, every one; the episode's
    bag (record=) holds them as the run's bag does."""
    env = ReachEnv(episode_s=0.4, record=tmp_path / "rollouts")
    policy = _policy(env, seed=4, scale=0.3)
    observations, infos = _rollout(env, policy, seed=11)
    env.close()
    assert max(i["max_kinetic_energy"] for i in infos) > 0.01  # the arm moved
    goal = infos[0]["goal"]
    policy_file = policy.save(tmp_path / "policy.json")
    _kecbf("run", "--out", str(tmp_path / "run"), "--no-plots", "--transport", "inprocess",
           "--duration", "0.4", "--set", f"controller.policy_file={policy_file}",
           "--set", f"controller.policy_goal={json.dumps(goal.tolist())}")
    run_states = _joint_states(next((tmp_path / "run").glob("*.mcap")))
    env_states = _joint_states(tmp_path / "rollouts" / "episode_0000.mcap")
    assert len(run_states) == len(env_states) == 401
    assert [m.data for m in run_states] == [m.data for m in env_states]
    # and the env's observations are those states, read back at each action
    decoded = [m.decode() for m in run_states[::env.frame_skip]]
    np.testing.assert_array_equal(observations[:, :7], [d.position for d in decoded])
    np.testing.assert_array_equal(observations[:, 7:14], [d.velocity for d in decoded])


def test_a_seed_reproduces_an_episode_and_recording_changes_nothing(tmp_path):
    a, b = ReachEnv(episode_s=0.2), ReachEnv(episode_s=0.2, record=tmp_path)
    policy = _policy(a, seed=1, scale=0.3)
    first, infos = _rollout(a, policy, seed=5)
    second, _ = _rollout(b, policy, seed=5)
    np.testing.assert_array_equal(first, second)
    other, _ = _rollout(a, policy, seed=6)  # another seed, another goal
    assert not np.array_equal(first[:, -3:], other[:, -3:])
    a.close()
    b.close()
    assert infos[-1]["status"] in ("inactive", "active", "saturated", "infeasible",
                                   "zero_velocity")


def test_a_rollouts_bag_is_read_by_report_render_and_refilter(tmp_path):
    env = ReachEnv(episode_s=0.3, record=tmp_path / "rollouts", k_max=0.05)
    _rollout(env, _policy(env, seed=2, scale=0.5), seed=0)
    env.close()
    bag = tmp_path / "rollouts" / "episode_0000.mcap"
    _kecbf("report", str(bag), "--out", str(tmp_path / "report"))
    assert list((tmp_path / "report").glob("*.png"))
    _kecbf("render", str(bag), "-o", str(tmp_path / "rollout.gif"), "--fps", "10",
           "--size", "160x120")
    assert (tmp_path / "rollout.gif").stat().st_size > 1000
    proc = _kecbf("refilter", str(bag), "-o", str(tmp_path / "refiltered.mcap"))
    summary = json.loads(proc.stdout[proc.stdout.index("{"):])
    # replaying the recording's own parameters gives its commands back
    assert summary["max_abs_diff_to_recorded_Nm"] < 1e-9, summary


def test_bad_actions_and_options_are_refused_with_the_reason():
    env = ReachEnv(episode_s=0.1)
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(7))
    env.reset(seed=0)
    with pytest.raises(gymnasium.error.InvalidAction, match=r"shape \(3,\).*shape \(7,\)"):
        env.step(np.zeros(3))
    with pytest.raises(gymnasium.error.InvalidAction, match="not finite"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"goal"):
        env.reset(options={"goal": [0.1, np.inf, 0.3]})
    env.close()
    with pytest.raises(ValueError, match=r"no parameter 'bogus'.*its parameters.*k_max"):
        ReachEnv(bogus=1.0)
    with pytest.raises(ValueError, match=r"filter='paper'.*agnostic"):
        ReachEnv(filter="paper")
    with pytest.raises(ValueError, match="no filter options"):
        ReachEnv(filter=None, hold_condition=False)
    with pytest.raises(ValueError, match=r"k_max"):
        ReachEnv(k_max=-1.0)
    with pytest.raises(ValueError, match="robot"):
        ReachEnv(robot="nope")
    # a filter option the node would refuse is refused the node's way
    with pytest.raises(ValueError, match=r"gamma"):
        ReachEnv(gamma=0.0)


def test_the_vectorised_env_runs_one_env_per_core():
    # spawned, not forked: this process has threads (Pinocchio, MuJoCo, pytest); the
    # "module:id" form registers the ids in each new process
    make = partial(gymnasium.make, "kecbf_ros.envs:kecbf/PandaReach-v0", episode_s=0.05)
    vector = gymnasium.vector.AsyncVectorEnv([make] * 2, context="spawn")
    observations, _ = vector.reset(seed=[1, 2])
    assert observations.shape == (2, 17)
    for _ in range(6):  # past one episode's end: the vector resets it
        observations, rewards, _, truncated, infos = vector.step(np.full((2, 7), 0.02))
    assert observations.shape == (2, 17) and np.all(np.isfinite(rewards))
    assert infos["kinetic_energy"].shape == (2,)
    vector.close()


def test_a_short_training_keeps_the_filtered_episodes_under_k_max(tmp_path):
    """Two generations each way: every filtered episode, training and evaluation, within
    K_max + 2 %; the unfiltered ones go past it (docs/learning.md has the full run)."""
    from kecbf_ros.envs.train import TrainOptions, train_both

    opts = TrainOptions(generations=2, population=3, goals=1, evaluation_goals=1,
                        episode_s=0.4, k_max=0.05)
    summary = train_both(tmp_path, opts, say=lambda text: None, progress=False)
    filtered, unfiltered = summary["runs"]["with filter"], summary["runs"]["without filter"]
    assert filtered["training_max_kinetic_energy"] <= 1.02 * opts.k_max
    assert filtered["evaluation_max_kinetic_energy"] <= 1.02 * opts.k_max
    assert unfiltered["training_max_kinetic_energy"] > opts.k_max
    assert (tmp_path / "train.png").stat().st_size > 10_000
    policy = ReachPolicy.load(filtered["policy"])
    assert policy.dof == 7 and policy.period == pytest.approx(0.01)


def test_the_controller_node_runs_a_policy_file_over_dds(tmp_path):
    """The deployment: the controller node with ``policy_file`` set, in a lockstep run over
    DDS, gives the joint states of the in-process run (and so of the env)."""
    env = ReachEnv(episode_s=0.1)
    policy_file = _policy(env, seed=7, scale=0.3).save(tmp_path / "policy.json")
    goal = json.dumps((env.home_position + [0.1, 0.1, 0.0]).tolist())
    env.close()
    runs = {}
    for transport in ("dds", "inprocess"):
        _kecbf("run", "--out", str(tmp_path / transport), "--no-plots", "--transport",
               transport, "--duration", "0.3", "--set", f"controller.policy_file={policy_file}",
               "--set", f"controller.policy_goal={goal}",
               "--set", "sim.lockstep_timeout=30")  # no step missed on a loaded machine
        runs[transport] = _joint_states(next((tmp_path / transport).glob("*.mcap")))
    assert len(runs["dds"]) == len(runs["inprocess"]) == 301
    assert [m.data for m in runs["dds"]] == [m.data for m in runs["inprocess"]]
    assert np.abs(runs["dds"][-1].decode().velocity).max() > 1e-3  # the policy moved it


def test_a_bad_policy_file_stops_the_run_with_the_reason(tmp_path):
    from kecbf_ros.errors import InvalidParameter

    bad = tmp_path / "policy.json"
    bad.write_text('{"format": "something else"}')
    with pytest.raises(InvalidParameter, match="policy_file.*a policy file of kecbf train"):
        ReachPolicy.load(bad)
    proc = subprocess.run([*KECBF, "run", "--out", str(tmp_path / "run"), "--no-plots",
                           "--transport", "inprocess", "--duration", "0.1", "--set",
                           f"controller.policy_file={tmp_path / 'missing.json'}"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "policy_file" in proc.stderr and "a policy file of kecbf train" in proc.stderr
    from kecbf_ros.core.impedance import CONTROLLER_PARAMETERS

    goal = next(p for p in CONTROLLER_PARAMETERS if p.name == "policy_goal")
    with pytest.raises(InvalidParameter, match="3 finite values or none"):
        goal.validate([0.4, float("nan"), 0.5])
    goal.validate([0.4, 0.1, 0.5])


def test_the_policy_loop_holds_each_torque_for_its_period_toward_the_newest_pose(arm_model):
    from kecbf_ros.contract import PANDA_HOME, PANDA_TORQUE_LIMITS
    from kecbf_ros.core.policy import PolicyLoop, reach_observation

    n = arm_model.dof
    weights = np.zeros(ReachPolicy.size(n))
    weights[:3 * n] = np.random.default_rng(0).normal(0, 0.3, 3 * n)  # goal error only
    policy = ReachPolicy(tuple(arm_model.joint_names), np.array(PANDA_TORQUE_LIMITS),
                         np.array(PANDA_HOME), 0.01, weights)
    home = np.array(PANDA_HOME)
    start = arm_model.ee_pose(home)[0]
    loop = PolicyLoop(policy, arm_model, start + [0.1, 0.0, 0.0])
    zero = np.zeros(n)
    first = loop.answer(0.0, home, zero)
    np.testing.assert_array_equal(first, policy.torque(
        reach_observation(arm_model, home, zero, start + [0.1, 0.0, 0.0])))
    moved = home + 0.05
    for k in range(1, 10):  # held for the period, whatever the state
        np.testing.assert_array_equal(loop.answer(k * 1e-3, moved, zero), first)
    loop.pose = (start - [0.0, 0.1, 0.0], np.eye(3))  # an equilibrium pose arrived
    np.testing.assert_array_equal(loop.answer(0.010, moved, zero), policy.torque(
        reach_observation(arm_model, moved, zero, start - [0.0, 0.1, 0.0])))
    assert loop.answer(0.010, moved, zero) is None  # not newer than the newest
    loop.enabled = False
    np.testing.assert_array_equal(loop.answer(0.011, moved, zero), zero)
    assert loop.stats["policy_evaluations"] == 2 and loop.stats["out_of_order_state"] == 1
    other = ReachPolicy(("a",) * n, policy.torque_scale, policy.home, 0.01, weights)
    with pytest.raises(Exception, match="controller's joints"):
        PolicyLoop(other, arm_model, start)


def test_the_shipped_policies_reach_the_goal_with_the_filter_and_exceed_k_max_without():
    """config/policies/ holds the two policies of docs/learning.md's training run: on a goal
    no training saw, the filtered one ends within 3 cm and K_max + 2 %, the other past K_max
    (their own environments, as trained: K_max 0.3 J, 1.5 s)."""
    from kecbf_ros.envs.train import episode
    from kecbf_ros.paths import config_dir

    k_max, goal_seed = 0.3, 987_654
    for name, filter_ in (("with_filter", "agnostic"), ("without_filter", None)):
        policy = ReachPolicy.load(config_dir() / "policies" / f"panda_reach_{name}.json")
        env = ReachEnv(filter=filter_, k_max=k_max, episode_s=1.5)
        result = episode(env, policy, goal_seed)
        env.close()
        if filter_:
            assert result["max_kinetic_energy"] <= 1.02 * k_max, result
            assert result["distance"] < 0.03, result
        else:
            assert result["max_kinetic_energy"] > k_max, result
