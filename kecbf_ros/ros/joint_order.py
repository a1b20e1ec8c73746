"""JointStates onto a fixed joint order, by name (or InvalidInput saying why not)."""

from collections.abc import Sequence

import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from kecbf_ros.errors import InvalidInput
from kecbf_ros.ros.cdr import JointStateData


class JointOrder:
    """Maps JointState messages onto a fixed joint order, by name. A message may carry other
    joints too (a gripper's, as a joint_state_broadcaster publishes them): they are left
    out; every joint of ours must be there, once."""

    def __init__(self, joint_names: Sequence[str]):
        self.names = tuple(joint_names)
        self._known: dict[tuple, np.ndarray] = {}  # a message's names -> our joints in it

    def _permutation(self, names: Sequence[str]) -> np.ndarray | None:
        """Index of each of our joints in the message; None when the order already fits."""
        if not names or tuple(names) == self.names:
            return None
        names = tuple(names)
        perm = self._known.get(names)
        if perm is not None:
            return perm
        missing = [n for n in self.names if n not in names]
        if missing or len(names) != len(set(names)):
            duplicated = sorted({n for n in names if names.count(n) > 1})
            raise InvalidInput(f"joint names {list(names)} do not hold each of "
                               f"{list(self.names)} once (missing: {missing}, "
                               f"duplicated: {duplicated})")
        if len(self._known) < 8:  # a stream repeats its names: a few orders are kept
            self._known[names] = perm = np.array([names.index(n) for n in self.names])
            return perm
        return np.array([names.index(n) for n in self.names])

    def field(self, msg: JointState | JointStateData, field_name: str) -> np.ndarray:
        """One field of a JointState (or the JointStateData of its bytes) in our order,
        finite, or InvalidInput saying why (from bytes in our order: a read-only view)."""
        values = np.asarray(getattr(msg, field_name), dtype=float)
        n = len(self.names)
        if msg.name and len(msg.name) != values.size:
            raise InvalidInput(
                f"{field_name} has {values.size} values for {len(msg.name)} names"
            )
        perm = self._permutation(msg.name)
        if perm is not None:
            values = values[perm]
        elif values.size != n:
            raise InvalidInput(f"{field_name} has {values.size} values; expected {n}")
        if not np.isfinite(values).all():
            raise InvalidInput(f"{field_name} has non-finite values: {values.tolist()}")
        return values

    def position_velocity(self, msg: JointState | JointStateData
                          ) -> tuple[np.ndarray, np.ndarray]:
        """q [rad] and dq [rad/s] of a JointState in our order, or InvalidInput."""
        return self.field(msg, "position"), self.field(msg, "velocity")

    def from_array(self, msg: Float64MultiArray) -> np.ndarray:
        values = np.asarray(msg.data, dtype=float)
        if values.size != len(self.names):
            raise InvalidInput(f"data has {values.size} values; expected {len(self.names)}")
        if not np.all(np.isfinite(values)):
            raise InvalidInput(f"data has non-finite values: {values.tolist()}")
        return values
