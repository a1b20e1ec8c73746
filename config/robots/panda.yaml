# Franka Emika Panda (the default): example-robot-data's URDF with its inertias; the plant
# `panda` adds the identified rotor inertia and friction (sim_bridge/plants.py).
urdf: panda_description/urdf/panda.urdf
joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5,
              panda_joint6, panda_joint7]
ee_frame: panda_hand_tcp      # the point the external wrench refers to
base_frame: panda_link0
home: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]   # [rad]
torque_limits: [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]   # [Nm] (the FCI's)
step: {axis: y, size: 0.4}    # the step scenario: the setpoint moves 40 cm along y
# the FCI: libfranka's 100 Hz torque low-pass and the 1000 Nm/s rate limit
command_cutoff_hz: 100.0
torque_rate_limit: 1000.0
plants: [panda, ideal]
