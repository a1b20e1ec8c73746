"""The sim's plants: the joint-side dynamics and command path of the arm it plays, from
published identification (no rclpy, no MuJoCo)."""

from dataclasses import dataclass

from kecbf_ros.contract import (
    PANDA_ARMATURE,
    PANDA_COMMAND_CUTOFF,
    PANDA_JOINT_DAMPING,
    PANDA_JOINT_FRICTION,
)


@dataclass(frozen=True)
class Plant:
    """Joint-side dynamics and command path of one plant; per joint, units in brackets."""

    armature: tuple[float, ...]  # [kg m^2] reflected rotor inertia
    joint_damping: tuple[float, ...]  # [Nm s/rad] viscous friction
    joint_friction: tuple[float, ...]  # [Nm] Coulomb friction
    command_cutoff_hz: float  # [Hz] low-pass of the commanded torque, 0 = off
    source: str


PLANTS = {
    # MuJoCo Menagerie franka_fr3/fr3.xml (google-deepmind/mujoco_menagerie): armature,
    # damping and frictionloss "identified in torque control", i.e. what is left of the
    # joint dynamics under the FCI's joint torque controller. Chosen over Menagerie's
    # franka_emika_panda/panda.xml (armature 0.1, hand-set, no friction) because these were
    # identified, and over Gaz et al. 2019 (RA-L, "Dynamic Identification of the Franka
    # Emika Panda Robot With Retrieval of Feasible Parameters Using Penalty-Based
    # Optimization"), whose friction is fitted to the sensed joint torques of a robot that
    # was not under torque control and has no rotor inertia (its model folds them into the
    # links). FR3 and Panda share the drive units (87 Nm / 12 Nm joints). The 100 Hz
    # cutoff is libfranka's kDefaultCutoffFrequency (franka_ros2 cutoff_frequency).
    "panda": Plant(armature=PANDA_ARMATURE, joint_damping=PANDA_JOINT_DAMPING,
                   joint_friction=PANDA_JOINT_FRICTION,
                   command_cutoff_hz=PANDA_COMMAND_CUTOFF,
                   source="MuJoCo Menagerie franka_fr3 (identified in torque control); "
                          "libfranka's 100 Hz torque low-pass"),
    "ideal": Plant(armature=(0.0,) * 7, joint_damping=(0.0,) * 7, joint_friction=(0.0,) * 7,
                   command_cutoff_hz=0.0, source="the URDF's links alone"),
}
