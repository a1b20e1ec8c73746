# UFACTORY xArm7 (7 joints): example-robot-data's xarm7.urdf with its inertias. No rotor
# inertia or joint friction is published with these sources, so only the plant `ideal`;
# no command low-pass or torque-rate limit is modelled.
urdf: xarm_description/urdf/xarm7.urdf
joint_names: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
ee_frame: link_eef
base_frame: link_base
home: [0.0, -0.3, 0.0, 1.2, 0.0, 1.5, 0.0]   # [rad]
step: {axis: y, size: 0.3}
# The last link's inertia is 1e-4 kg m^2 (the Panda's 6.7e-3): the controller's default
# rotational and null-space damping (1 and 0.5 Nm s/rad) make its 1 kHz loop unstable on
# it (damping / inertia x 1 ms > 2); these keep it stable.
gains: {rotational_stiffness: 2.0, rotational_damping: 0.05, nullspace_stiffness: 0.5,
        nullspace_damping: 0.05}
command_cutoff_hz: 0.0
torque_rate_limit: 0.0
plants: [ideal]
