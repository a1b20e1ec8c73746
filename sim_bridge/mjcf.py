"""The MuJoCo model of the arm, built from the same URDF as the filter's Pinocchio model."""

import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence

import mujoco

from kecbf_ros.paths import cmeel_share_dir

INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}


def build_mjcf_from_urdf(urdf_path: str, joint_names: Sequence[str]) -> str:
    """URDF text MuJoCo can compile: visuals dropped (.dae meshes), ``package://`` resolved,
    joints not in ``joint_names`` fixed at 0."""
    share = str(cmeel_share_dir())
    root = ET.parse(urdf_path).getroot()
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    for joint in root.findall("joint"):
        if joint.get("type") != "fixed" and joint.get("name") not in joint_names:
            joint.set("type", "fixed")
            for tag in ("limit", "mimic", "dynamics"):
                for element in joint.findall(tag):
                    joint.remove(element)
    for mesh in root.iter("mesh"):
        mesh.set("filename", mesh.get("filename").replace("package://", share + os.sep))
    extension = ET.SubElement(root, "mujoco")
    compiler = ET.SubElement(extension, "compiler")
    compiler.set("discardvisual", "false")
    compiler.set("fusestatic", "false")
    compiler.set("strippath", "false")
    return ET.tostring(root, encoding="unicode")


def middle_link(urdf_path: str, joint_names: Sequence[str]) -> str:
    """The link the middle joint of ``joint_names`` moves: what the snapshot camera looks
    at (the Panda's panda_link4)."""
    middle = joint_names[len(joint_names) // 2]
    for joint in ET.parse(urdf_path).getroot().findall("joint"):
        if joint.get("name") == middle:
            return joint.find("child").get("link")
    raise ValueError(f"joint {middle!r} is not in {urdf_path}")


def decorate(spec: "mujoco.MjSpec", gravity_compensation: bool = True,
             camera_target: str = "panda_link4") -> None:
    """Actuators are not used (torque goes to qfrc_applied); gravity compensation, no
    contacts, and a floor, light and camera for offscreen snapshots."""
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0 if gravity_compensation else 0.0
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = 0, 0
        geom.rgba = [0.85, 0.85, 0.9, 1.0]
    world = spec.worldbody
    floor = world.add_geom()
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [2, 2, 0.01]
    floor.rgba = [0.3, 0.35, 0.4, 1]
    floor.contype, floor.conaffinity = 0, 0
    light = world.add_light()
    light.pos = [0, 0, 3]
    light.dir = [0, 0, -1]
    camera = world.add_camera()
    camera.name = "side"
    camera.pos = [1.8, 1.2, 1.0]
    camera.mode = mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
    camera.targetbody = camera_target
