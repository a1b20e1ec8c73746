"""A reach policy for a torque-controlled arm, without rclpy: what ``kecbf train`` learns in
the Gymnasium environment (kecbf_ros/envs) and what the controller node runs from a policy
file as the nominal controller. Pure numpy; the end effector's position from the arm's
Pinocchio model.

The observation is ``(q [rad], dq [rad/s], e [m])``, ``e`` the goal's position less the end
effector's, in the base frame. The policy is linear task-space feedback, squashed into the
action box [-1, 1] (the action times ``torque_scale`` is the nominal torque [Nm], gravity
excluded, as the FCI takes it):

    a = clip(W e / E_SCALE + d * dq / DQ_SCALE + p * (q - home) / Q_SCALE, -1, 1)

``W`` (n x 3), ``d`` and ``p`` (n each): 5 n numbers, few enough for a black-box optimiser
(CMA-ES) to train in minutes. The controller evaluates it every ``period`` and holds the
torque in between, as the environment holds each action for its steps.
"""

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kecbf_ros.errors import InvalidParameter

E_SCALE = 0.1  # [m] a goal error of this size is one unit of the feature
DQ_SCALE = 1.0  # [rad/s]
Q_SCALE = 0.5  # [rad]
POLICY_FORMAT = "kecbf_ros/reach-policy/1"
STAMP_SLACK = 1e-6  # [s]


def reach_observation(model, q: np.ndarray, dq: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The observation (q, dq, goal - end-effector position), shape (2 n + 3,), of the arm
    ``model`` (ArmModel) at q [rad], dq [rad/s], the goal [m] in the base frame."""
    return np.concatenate((q, dq, goal - model.ee_pose(q)[0]))


@dataclass(frozen=True)
class ReachPolicy:
    """The trained policy and what it was trained for: the joints, the torque box each
    action entry is scaled to [Nm], the posture its ``p`` term holds [rad], and how long
    each action is held [s]."""

    joint_names: tuple[str, ...]
    torque_scale: np.ndarray  # [Nm], shape (n,)
    home: np.ndarray  # [rad], shape (n,)
    period: float  # [s]
    weights: np.ndarray  # shape (5 n,): W row by row, then d, then p

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @staticmethod
    def size(dof: int) -> int:
        """How many numbers the policy of an arm of ``dof`` joints has."""
        return 5 * dof

    def action(self, observation: np.ndarray) -> np.ndarray:
        """The action in [-1, 1], shape (n,), for one observation (reach_observation)."""
        n = self.dof
        q, dq, e = observation[:n], observation[n:2 * n], observation[2 * n:2 * n + 3]
        w = self.weights
        gain, damping, posture = w[:3 * n].reshape(n, 3), w[3 * n:4 * n], w[4 * n:]
        a = gain.dot(e / E_SCALE) + damping * (dq / DQ_SCALE) + \
            posture * ((q - self.home) / Q_SCALE)
        return np.clip(a, -1.0, 1.0)

    def torque(self, observation: np.ndarray) -> np.ndarray:
        """The nominal torque [Nm] of one observation: the action times the torque box."""
        return self.action(observation) * self.torque_scale

    def save(self, path: str | Path, **about) -> Path:
        """The policy as a JSON file (``about``: what it was trained with, kept alongside)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({
            "format": POLICY_FORMAT, "joint_names": list(self.joint_names),
            "torque_scale": self.torque_scale.tolist(), "home": self.home.tolist(),
            "period": self.period, "weights": self.weights.tolist(), "about": about},
            indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "ReachPolicy":
        """A policy file written by ``save``; InvalidParameter (policy_file) saying what is
        wrong with it otherwise."""
        try:
            data = json.loads(Path(path).read_text())
            if data.get("format") != POLICY_FORMAT:
                raise ValueError(f"format {data.get('format')!r}, not {POLICY_FORMAT!r}")
            policy = cls(tuple(data["joint_names"]),
                         np.array(data["torque_scale"], dtype=float),
                         np.array(data["home"], dtype=float), float(data["period"]),
                         np.array(data["weights"], dtype=float))
            policy.validate()
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise InvalidParameter("policy_file", str(path),
                                   f"a policy file of kecbf train ({err})") from None
        return policy

    def validate(self) -> "ReachPolicy":
        n = self.dof
        if self.torque_scale.shape != (n,) or not np.all(self.torque_scale > 0):
            raise ValueError(f"torque_scale: {n} numbers > 0 [Nm]")
        if self.home.shape != (n,) or not np.all(np.isfinite(self.home)):
            raise ValueError(f"home: {n} finite angles [rad]")
        if self.weights.shape != (self.size(n),) or not np.all(np.isfinite(self.weights)):
            raise ValueError(f"weights: {self.size(n)} finite numbers")
        if not self.period > 0:
            raise ValueError("period: > 0 [s]")
        return self


class PolicyLoop:
    """The controller's work per joint state when it runs a policy (the node's
    ``policy_file``): the observation of the state to the goal (``pose``'s position: the
    newest ``impedance/equilibrium_pose``, else the ``goal`` it starts with), the policy's
    torque evaluated every ``period`` and held in between, as the environment holds an
    action. The same interface as ImpedanceLoop: ``answer``, ``diagnostic``, ``stats``,
    ``enabled``, ``pose``."""

    def __init__(self, policy: ReachPolicy, model, goal: np.ndarray):
        if tuple(model.joint_names) != policy.joint_names:
            raise InvalidParameter("policy_file", list(policy.joint_names),
                                   f"a policy of the controller's joints "
                                   f"{list(model.joint_names)}")
        self.policy, self.model = policy, model
        self.pose: tuple[np.ndarray, np.ndarray] | None = (np.asarray(goal, dtype=float),
                                                           np.eye(3))
        self.enabled = True
        self.newest: float | None = None  # stamp of the newest state answered [s]
        self._next: float | None = None  # when the policy is evaluated again [s]
        self._torque = np.zeros(policy.dof)
        self.stats = dict(nominals=0, rejected_state=0, rejected_pose=0, nonfinite_nominal=0,
                          out_of_order_state=0, policy_evaluations=0)

    def answer(self, stamp: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray | None:
        """The nominal [Nm] for the state at ``stamp`` [s]; None for a state not newer than
        the newest answered."""
        if self.newest is not None and not stamp > self.newest:
            self.stats["out_of_order_state"] += 1
            return None
        self.newest = stamp
        # 1 us of slack: stamps [s] are ns counts times 1e-9, a period is a sum of steps
        if self._next is None or stamp >= self._next - STAMP_SLACK:
            self._next = stamp + self.policy.period
            self.stats["policy_evaluations"] += 1
            with np.errstate(all="ignore"):
                u = self.policy.torque(reach_observation(self.model, q, dq, self.pose[0]))
            finite = bool(np.all(np.isfinite(u)))
            self.stats["nonfinite_nominal"] += int(not finite)
            self._torque = u if finite else np.zeros(self.policy.dof)
        self.stats["nominals"] += 1
        return self._torque.copy() if self.enabled else np.zeros(self.policy.dof)

    def diagnostic(self) -> tuple[str, str, dict]:
        """The controller's /diagnostics status: (level, message, the counts)."""
        rejected = self.stats["rejected_state"] + self.stats["rejected_pose"]
        level, message = ("WARN", f"{rejected} inputs rejected") if rejected else \
            ("OK", "waiting for joint states" if not self.stats["nominals"] else
             "running the policy")
        return level, message, dict(self.stats)
