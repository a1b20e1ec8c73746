# Universal Robots UR5 (6 joints): example-robot-data's ur5_robot.urdf with its inertias.
# No rotor inertia or joint friction of the UR5 is published with these sources, so only
# the plant `ideal` (the URDF's links); no command low-pass or torque-rate limit is modelled
# (UR's direct torque interface documents neither).
urdf: ur_description/urdf/ur5_robot.urdf
joint_names: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint,
              wrist_2_joint, wrist_3_joint]
ee_frame: tool0
base_frame: base_link
home: [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]   # [rad]: the tool 40 cm out, elbow up
step: {axis: y, size: 0.3}
command_cutoff_hz: 0.0
torque_rate_limit: 0.0
plants: [ideal]
