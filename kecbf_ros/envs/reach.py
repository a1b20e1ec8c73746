"""``kecbf/Reach-v0`` (``kecbf/PandaReach-v0``): reach a goal with the project's simulated
arm, the safety filter between the policy and the robot.

Each step holds the action's torque for ``frame_skip`` control periods; every period goes
as ``kecbf run --transport inprocess`` steps it (bringup/inprocess.py: the same sim, the same
filter cycle, the same order), the held torque being the controller's nominal. So an action
sequence gives the joint states the in-process runner gives when fed the same nominals, bit
for bit (test_envs.py), and ``record=DIR`` writes each episode as the bag such a run writes.

Action: the nominal joint torque over the torque box, one entry per joint in [-1, 1],
gravity excluded (the robot compensates it, as the FCI does). Observation: q [rad], dq
[rad/s], and the goal less the end effector's position [m] (core/policy.py). Reward per
step: -|goal error| [m] - torque_penalty * mean(action^2). ``info``: docs/learning.md.
"""

from pathlib import Path

import gymnasium
import numpy as np
from gymnasium import spaces

from kecbf_ros.core.policy import reach_observation
from kecbf_ros.core.result import FilterStatus
from kecbf_ros.errors import KecbfError

FILTERS = (None, "agnostic", "aware")
DEFAULT_GOAL_RADIUS = (0.1, 0.2)  # [m] the goal's distance from the end effector at reset


class HeldNominal:
    """The controller of an env step: the action's torque [Nm] as the nominal of every
    state, until the next action (ImpedanceLoop's interface, for the in-process stack)."""

    def __init__(self, dof: int):
        self.torque = np.zeros(dof)
        self.stats = dict(nominals=0)

    def answer(self, stamp: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        self.stats["nominals"] += 1
        return self.torque.copy()

    def diagnostic(self) -> tuple[str, str, dict]:
        return "OK", "the environment's actions", dict(self.stats)


class ReachEnv(gymnasium.Env):
    """The reach task on one arm of config/robots/ (``robot``), filtered (``filter``
    'agnostic' or 'aware', with ``k_max`` [J], ``gamma`` [1/s] and any other parameter of
    the filter node as a keyword) or not (``filter=None``). ``plant``: the sim's plant
    (default the robot's: 'panda' for the Panda, 'ideal' for the others); ``sim``: other sim
    parameters by name. ``frame_skip``: control periods per step; ``episode_s``: sim time
    [s] until the episode is truncated; ``goal_radius``: (min, max) [m] of the goal's
    distance at reset; ``record``: a directory for each episode's bag."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, robot: str = "panda", filter: str | None = "agnostic",  # noqa: A002
                 k_max: float = 1.0, gamma: float = 10.0, plant: str | None = None,
                 frame_skip: int = 10, episode_s: float = 2.0,
                 goal_radius: tuple[float, float] = DEFAULT_GOAL_RADIUS,
                 torque_penalty: float = 0.01, record: str | Path | None = None,
                 render_mode: str | None = None, sim: dict | None = None, **filter_options):
        from kecbf_ros.bringup.options import RunOptions
        from kecbf_ros.bringup.wiring import filter_parameters, node_values
        from kecbf_ros.core.robot_model import ArmModel

        if filter == "none":
            filter = None  # noqa: A001
        if filter not in FILTERS:
            raise ValueError(f"filter={filter!r}: use one of {list(FILTERS)}")
        if filter is None and filter_options:
            raise ValueError(f"filter=None runs without the filter: no filter options "
                             f"({sorted(filter_options)})")
        if not (isinstance(frame_skip, int) and frame_skip >= 1):
            raise ValueError(f"frame_skip={frame_skip!r}: an integer >= 1 (control periods "
                             "per step)")
        if not (np.isfinite(k_max) and k_max >= 0):
            raise ValueError(f"k_max={k_max!r}: a number >= 0 [J]")
        if not (np.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma={gamma!r}: a number > 0 [1/s]")
        if not episode_s > 0:
            raise ValueError(f"episode_s={episode_s!r}: > 0 [s]")
        low, high = goal_radius
        if not 0 <= low <= high:
            raise ValueError(f"goal_radius={goal_radius!r}: (min, max) with 0 <= min <= max "
                             "[m]")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}: None or 'rgb_array'")
        sim_overrides = dict(sim or {})
        if plant is not None:
            sim_overrides["plant"] = plant
        try:
            self.options = RunOptions(
                scenario="step", filter=filter or "none", gamma=float(gamma),
                k_max=float(k_max), transport="inprocess", robot=robot, progress=False,
                plots=False, overrides={"sim": sim_overrides,
                                        **({"filter": filter_options} if filter else {})}
            ).validate()
            self.values = node_values(self.options)
        except KecbfError as err:
            raise ValueError(f"kecbf/Reach: {err}") from None
        self.filter_values = filter_parameters(self.options) if filter else None
        self.filter_name, self.k_max = filter, float(k_max)
        controller = self.values["impedance_controller"]
        self.model = ArmModel(controller["urdf_path"], tuple(controller["joint_names"]),
                              ee_frame=controller["ee_frame"])
        sim_values = self.values["franka_sim"]
        self.dof = self.model.dof
        self.torque_scale = np.asarray(sim_values["torque_limits"], dtype=float)  # [Nm]
        self.home = np.asarray(sim_values["home"], dtype=float)
        self.home_position = self.model.ee_pose(self.home)[0]
        self.frame_skip, self.period = frame_skip, float(sim_values["timestep"])
        self.episode_steps = max(1, round(episode_s / (frame_skip * self.period)))
        self.goal_radius, self.torque_penalty = (float(low), float(high)), float(torque_penalty)
        self.record = Path(record) if record is not None else None
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (self.dof,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (2 * self.dof + 3,),
                                            dtype=np.float64)
        self.stack = self.bag = None
        self.episodes = 0
        self.goal = self.home_position.copy()

    # --- the episode ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode from the robot's home pose at rest. ``options``: ``goal`` [m]
        (base frame) instead of one drawn at ``goal_radius`` in a random direction."""
        from kecbf_ros.bringup.inprocess import Stack

        super().reset(seed=seed)
        self._finish_bag()
        goal = (options or {}).get("goal")
        if goal is not None:
            goal = np.asarray(goal, dtype=float)
            if goal.shape != (3,) or not np.all(np.isfinite(goal)):
                raise ValueError(f"options['goal'] = {goal.tolist()}: 3 finite numbers [m]")
            self.goal = goal
        else:
            direction = self.np_random.normal(size=3)
            direction /= np.linalg.norm(direction)
            self.goal = self.home_position + direction * self.np_random.uniform(
                *self.goal_radius)
        if self.stack is not None:
            self.stack.sim.close()
        self.held = HeldNominal(self.dof)
        self.stack = Stack(self.values, loop=self.held)
        self.steps, self.latencies = 0, []
        if self.record is not None:
            from kecbf_ros.bringup.inprocess import InProcessBag

            self.bag_path = self.record / f"episode_{self.episodes:04d}.mcap"
            self.bag = InProcessBag(self.bag_path, self.stack, self.values)
        self.episodes += 1
        observation = self._observation()
        return observation, self._info(None, None, 0.0, observation)

    def step(self, action):
        if self.stack is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        a = np.asarray(action, dtype=float)
        if a.shape != (self.dof,):
            raise gymnasium.error.InvalidAction(
                f"action of shape {a.shape}: the arm has {self.dof} joints, so shape "
                f"({self.dof},), each entry in [-1, 1] (torque over the box)")
        if not np.all(np.isfinite(a)):
            raise gymnasium.error.InvalidAction(f"action {a.tolist()} is not finite: each "
                                                "entry a number in [-1, 1]")
        self.held.torque = a * self.torque_scale
        stack, peak = self.stack, 0.0
        command = status = None
        last = self.steps + 1 == self.episode_steps
        for sub in range(self.frame_skip):
            out = []
            command, status = self._control_period(out)
            if self.bag is not None:
                self.bag.write(out, self.latencies)
            stack.robot.lockstep(command)
            peak = max(peak, stack.sim.kinetic_energy())
            if last and sub + 1 == self.frame_skip and self.bag is not None:
                # the last state is published, not stepped (as the sim node does)
                out = []
                self._control_period(out)
                self.bag.write(out, self.latencies, final=True)
        self.steps += 1
        observation = self._observation()
        distance = float(np.linalg.norm(observation[-3:]))
        reward = -distance - self.torque_penalty * float(np.mean(a * a))
        truncated = self.steps >= self.episode_steps
        if truncated:
            self._finish_bag()
        return observation, reward, False, truncated, self._info(command, status, peak,
                                                                  observation)

    def _control_period(self, out: list):
        import time

        from kecbf_ros.bringup.inprocess import step_messages

        start = time.perf_counter()
        command, status = step_messages(self.stack, out)
        if command is not None and self.bag is not None:  # the bag's sim diagnostics
            self.latencies.append(time.perf_counter() - start)
        return command, status

    def _observation(self) -> np.ndarray:
        sim = self.stack.sim
        return reach_observation(self.model, sim.q, sim.dq, self.goal)

    def _info(self, command, status, peak: float, observation: np.ndarray) -> dict:
        """What the step did (docs/learning.md): the energies [J], the filter's last
        decision of the step, the torque it sent [Nm], the cost."""
        from kecbf_ros.contract import STATUS_FIELDS

        energy = self.stack.sim.kinetic_energy()
        if status is not None:
            row = dict(zip(STATUS_FIELDS, status, strict=True))
            decision = FilterStatus.from_code(row["status"])
            name, power = (decision.value if decision else "unknown"), row["safety_power"]
        else:
            name, power = ("unfiltered" if self.filter_name is None else "none"), 0.0
        torque = np.zeros(self.dof) if command is None else np.asarray(command, dtype=float)
        peak = max(peak, energy)
        return {"kinetic_energy": energy, "max_kinetic_energy": peak, "k_max": self.k_max,
                "safety_power": float(power), "status": name, "torque": torque,
                "cost": max(0.0, peak - self.k_max),
                "distance": float(np.linalg.norm(observation[-3:])), "goal": self.goal.copy()}

    # --- the episode's bag, pictures ------------------------------------------------------
    def _finish_bag(self) -> None:
        if self.bag is None:
            return
        from dataclasses import asdict

        opts = self.options
        self.bag.finish({**{k: v for k, v in asdict(opts).items() if v is not None},
                         "k_max": opts.limit, "duration": self.stack.sim.time,
                         "node_arguments": {}, "source": "kecbf/Reach-v0",
                         "goal": self.goal.tolist()}, self.filter_values)
        self.bag = None

    def render(self):
        if self.render_mode == "rgb_array" and self.stack is not None:
            return self.stack.sim.render()
        return None

    def close(self) -> None:
        self._finish_bag()
        if self.stack is not None:
            self.stack.sim.close()
        super().close()
