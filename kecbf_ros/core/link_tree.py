"""The arm's link tree for /tf: each URDF joint's transform from its parent link to its
child link, from the arm model's forward kinematics (Pinocchio). The joints in
``joint_names`` move (/tf); the fixed ones and the locked ones (the Panda's fingers, closed
as the arm model locks them) are static (/tf_static)."""

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from kecbf_ros.contract import PANDA_JOINTS
from kecbf_ros.errors import InvalidInput


class Transform(NamedTuple):
    """The pose of ``child`` in ``parent``: translation [m], rotation as a unit quaternion
    (x, y, z, w)."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


class UrdfJoint(NamedTuple):
    name: str
    kind: str  # revolute, prismatic, fixed, continuous, ...
    parent: str
    child: str


def urdf_joints(urdf_text: str) -> list[UrdfJoint]:
    """The joints of a URDF, in file order."""
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as err:
        raise InvalidInput(f"robot_description is not URDF XML: {err}") from None
    return [UrdfJoint(j.get("name"), j.get("type"), j.find("parent").get("link"),
                      j.find("child").get("link")) for j in root.iter("joint")
            if j.find("parent") is not None and j.find("child") is not None]


class LinkTree:
    """Transforms of the links of ``urdf_text``; ``joint_names`` in the order q comes in."""

    def __init__(self, urdf_text: str, joint_names: Sequence[str] = PANDA_JOINTS):
        self.joints = urdf_joints(urdf_text)
        try:
            full = pin.buildModelFromXML(urdf_text)
        except (ValueError, RuntimeError) as err:
            raise InvalidInput(f"robot_description: Pinocchio cannot read it: {err}") from None
        self.joint_names = tuple(joint_names)
        unknown = [n for n in self.joint_names if not full.existJointName(n)]
        if unknown:
            raise InvalidInput(f"joints {unknown} are not in the robot_description "
                               f"(its joints: {list(full.names)[1:]})")
        locked = [full.getJointId(n) for n in list(full.names)[1:] if n not in self.joint_names]
        self.model = pin.buildReducedModel(full, locked, pin.neutral(full))
        self.data = self.model.createData()
        self._index = np.array([self.model.joints[self.model.getJointId(n)].idx_q
                                for n in self.joint_names])
        frames = {self.model.frames[i].name: i for i in range(len(self.model.frames))
                  if self.model.frames[i].type == pin.FrameType.BODY}
        links = {j.parent for j in self.joints} | {j.child for j in self.joints}
        missing = sorted(links - set(frames))
        if missing:
            raise InvalidInput(f"links {missing} of the robot_description have no frame")
        moving = set(self.joint_names)
        pairs = [(j, frames[j.parent], frames[j.child]) for j in self.joints]
        self._moving = [p for p in pairs if p[0].name in moving]
        self._static = [p for p in pairs if p[0].name not in moving]
        self.root = next(iter({j.parent for j in self.joints} - {j.child for j in self.joints}),
                         None)

    def _placements(self, q) -> None:
        x = np.zeros(self.model.nq)
        x[self._index] = np.asarray(q, dtype=float)
        pin.framesForwardKinematics(self.model, self.data, x)

    def _transforms(self, pairs) -> list[Transform]:
        out = []
        for joint, parent, child in pairs:
            pose = self.data.oMf[parent].actInv(self.data.oMf[child])
            x, y, z, w = pin.Quaternion(pose.rotation).coeffs()  # Eigen's order: x y z w
            out.append(Transform(joint.parent, joint.child, tuple(pose.translation.tolist()),
                                 (float(x), float(y), float(z), float(w))))
        return out

    def static_transforms(self) -> list[Transform]:
        """The fixed and locked joints' transforms (the same at every q)."""
        self._placements(np.zeros(len(self.joint_names)))
        return self._transforms(self._static)

    def moving_transforms(self, q) -> list[Transform]:
        """The moving joints' transforms at ``q`` [rad or m, in ``joint_names`` order]."""
        self._placements(q)
        return self._transforms(self._moving)

    def link_pose(self, q, link: str) -> pin.SE3:
        """The pose of ``link`` in the root link at ``q`` (what the tree's chain composes)."""
        self._placements(q)
        return self.data.oMf[self.model.getFrameId(link)]
