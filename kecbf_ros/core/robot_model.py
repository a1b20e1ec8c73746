"""Rigid-body model of the arm from its URDF, via Pinocchio.

Joints not listed in ``joint_names`` (the Panda's two finger joints) are locked at 0
(closed), so the filter and the sim see the same 7-DoF arm and the same mass matrix.
"""

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin

from kecbf_ros.contract import PANDA_EE_FRAME, PANDA_JOINTS
from kecbf_ros.core import compiled
from kecbf_ros.errors import InvalidParameter
from kecbf_ros.paths import resolve_urdf


class ArmModel:
    """Mass matrix, gravity, Jacobian and forward dynamics of a serial arm.

    Vectors are in the order of ``joint_names``: q [rad], dq [rad/s], tau [Nm].
    """

    def __init__(
        self,
        urdf_path: str | Path = "",
        joint_names: Sequence[str] = PANDA_JOINTS,
        ee_frame: str = PANDA_EE_FRAME,
        armature: Sequence[float] | float = 0.0,
    ):
        self.urdf_path = resolve_urdf(str(urdf_path))
        full = pin.buildModelFromUrdf(str(self.urdf_path))
        self.joint_names = tuple(joint_names)
        unknown = [n for n in self.joint_names if not full.existJointName(n)]
        if unknown:
            raise InvalidParameter(
                "joint_names", list(self.joint_names),
                f"joints of {self.urdf_path.name} (unknown: {unknown}; "
                f"known: {list(full.names)[1:]})",
            )
        locked = [
            full.getJointId(name) for name in list(full.names)[1:] if name not in self.joint_names
        ]
        self.model = pin.buildReducedModel(full, locked, pin.neutral(full))
        self.data = self.model.createData()
        if self.model.nq != len(self.joint_names) or self.model.nv != len(self.joint_names):
            raise InvalidParameter(
                "joint_names", list(self.joint_names), "one-DoF joints only (revolute/prismatic)"
            )
        # user order -> Pinocchio order (identity for the Panda)
        self._index = np.array(
            [self.model.joints[self.model.getJointId(n)].idx_q for n in self.joint_names]
        )
        self._in_model_order = bool(np.array_equal(self._index, np.arange(len(self._index))))
        # D in user order from crba's upper triangle: entry (i, j) is crba's (a, b) with
        # a <= b, the model indices of joints i and j sorted
        model_i, model_j = np.meshgrid(self._index, self._index, indexing="ij")
        self._mass_rows = np.minimum(model_i, model_j)
        self._mass_cols = np.maximum(model_i, model_j)
        if not self.model.existFrame(ee_frame):
            raise InvalidParameter("ee_frame", ee_frame, f"a frame of {self.urdf_path.name}")
        self.ee_frame = ee_frame
        self._ee_id = self.model.getFrameId(ee_frame)
        self.dof = len(self.joint_names)
        # Reflected rotor inertia [kg m^2] on each joint's diagonal of D(q) (Pinocchio's
        # crba and aba include it); 0 = the rigid links of the URDF alone.
        try:
            rotor = np.broadcast_to(np.asarray(armature, dtype=float), (self.dof,))
        except ValueError:
            raise InvalidParameter("armature", armature, f"{self.dof} numbers >= 0 [kg m^2]")\
                from None
        if not np.all(np.isfinite(rotor)) or np.any(rotor < 0):
            raise InvalidParameter("armature", rotor.tolist(), f"{self.dof} numbers >= 0 "
                                   "[kg m^2]")
        self.model.armature[self._index] = rotor
        # the same arm without gravity: its non-linear effects are C(q, dq) dq in one call
        self._no_gravity = self.model.copy()
        self._no_gravity.gravity.linear[:] = 0.0
        self._no_gravity_data = self._no_gravity.createData()

    def _to_model(self, v: np.ndarray) -> np.ndarray:
        """v in Pinocchio's order (v itself where that is the user's: Pinocchio only
        reads it)."""
        if self._in_model_order:
            return v if type(v) is np.ndarray and v.dtype == np.float64 else \
                np.asarray(v, dtype=float)
        out = np.empty(self.dof)
        out[self._index] = v
        return out

    def _from_model(self, v: np.ndarray) -> np.ndarray:
        """A new array of Pinocchio's v in the user's order (v is Pinocchio's buffer)."""
        return np.array(v) if self._in_model_order else np.asarray(v)[self._index]

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """D(q), symmetric, shape (n, n) [kg m^2]."""
        return self._symmetric(pin.crba(self.model, self.data, self._to_model(q)))

    def inverse_mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """D(q)^-1, symmetric, shape (n, n) [1/(kg m^2)]: Pinocchio's computeMinverse (a
        quarter of an eigendecomposition's time on the Panda)."""
        return self._symmetric(pin.computeMinverse(self.model, self.data, self._to_model(q)))

    def _symmetric(self, upper: np.ndarray) -> np.ndarray:
        """A new symmetric matrix in the user's order of Pinocchio's upper triangle (crba's,
        computeMinverse's): compiled where that order is the model's, else by precomputed
        indices (a quarter of np.triu's time)."""
        loops = compiled.loops
        if loops is not None and self._in_model_order and self.dof <= loops.MAX_JOINTS:
            out = np.empty((self.dof, self.dof))
            loops.symmetric(upper, out)
            return out
        return upper[self._mass_rows, self._mass_cols]

    def kinetic_energy(self, q: np.ndarray, dq: np.ndarray) -> float:
        """1/2 dq^T D(q) dq [J]."""
        return 0.5 * float(dq.dot(self.mass_matrix(q)).dot(dq))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q) [Nm], shape (n,)."""
        return self._from_model(pin.computeGeneralizedGravity(self.model, self.data,
                                                              self._to_model(q)))

    def coriolis(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, dq) dq [Nm], shape (n,): the non-linear effects without gravity."""
        qm, dqm = self._to_model(q), self._to_model(dq)
        return self._from_model(pin.nonLinearEffects(self._no_gravity, self._no_gravity_data,
                                                     qm, dqm))

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Jacobian of the end-effector frame, base-aligned axes: rows (v, w), shape (6, n)."""
        qm = self._to_model(q)
        J = pin.computeFrameJacobian(
            self.model, self.data, qm, self._ee_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        return J[:, self._index]

    def ee_jacobian_and_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``ee_jacobian(q)`` and ``ee_pose(q)`` from one forward kinematics pass."""
        qm = self._to_model(q)
        pin.computeJointJacobians(self.model, self.data, qm)  # includes forward kinematics
        pin.updateFramePlacement(self.model, self.data, self._ee_id)
        J = pin.getFrameJacobian(self.model, self.data, self._ee_id,
                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        placement = self.data.oMf[self._ee_id]
        return J[:, self._index], placement.translation.copy(), placement.rotation.copy()

    def ee_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position [m], shape (3,), and rotation matrix, shape (3, 3), in base."""
        pin.framesForwardKinematics(self.model, self.data, self._to_model(q))
        placement = self.data.oMf[self._ee_id]
        return placement.translation.copy(), placement.rotation.copy()

    def ee_positions(self, q: np.ndarray) -> np.ndarray:
        """End-effector positions [m], shape (N, 3), of joint angles [rad], shape (N, n)."""
        return np.array([self.ee_pose(row)[0] for row in q]) if len(q) else np.zeros((0, 3))

    def forward_dynamics(
        self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, gravity: bool = True
    ) -> np.ndarray:
        """ddq [rad/s^2] of D ddq + C dq + g = tau (g dropped when ``gravity`` is False)."""
        qm, dqm, taum = self._to_model(q), self._to_model(dq), self._to_model(tau)
        if not gravity:
            taum = taum + pin.computeGeneralizedGravity(self.model, self.data, qm)
        return self._from_model(pin.aba(self.model, self.data, qm, dqm, taum))

    def frame_id(self, frame: str) -> int:
        """Pinocchio's index of a URDF frame; InvalidParameter naming the known ones."""
        if not self.model.existFrame(frame):
            known = [f.name for f in self.model.frames][1:]
            raise InvalidParameter("frame", frame, f"a frame of {self.urdf_path.name} "
                                   f"(known: {known})")
        return self.model.getFrameId(frame)

    def point_kinematics(self, q: np.ndarray, dq: np.ndarray, frame_ids: Sequence[int]):
        """For each frame origin: position p [m] (3,), the linear Jacobian J [m/rad]
        (3, n) and its time variation dJ/dt [m/(rad s)] (3, n), base-aligned axes; and the
        Coriolis matrix C(q, dq) [kg m^2/s] (n, n) with dD/dt = C + C^T. One forward pass
        of Pinocchio for all frames (analytic: no finite differences)."""
        qm, dqm = self._to_model(q), self._to_model(dq)
        # the joint Jacobians too (Pinocchio's docstring: "similar to computeJointJacobians")
        pin.computeJointJacobiansTimeVariation(self.model, self.data, qm, dqm)
        pin.updateFramePlacements(self.model, self.data)
        frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        index = None if self._in_model_order else self._index  # fancy indexing costs here
        out = []
        for fid in frame_ids:
            J = pin.getFrameJacobian(self.model, self.data, fid, frame)[:3]
            dJ = pin.getFrameJacobianTimeVariation(self.model, self.data, fid, frame)[:3]
            if index is not None:
                J, dJ = J[:, index], dJ[:, index]
            out.append((self.data.oMf[fid].translation.copy(), J, dJ))
        C = pin.computeCoriolisMatrix(self.model, self.data, qm, dqm)
        return out, (C.copy() if index is None else C[np.ix_(index, index)])

