# franka_sim: MuJoCo Panda playing the Franka Control Interface.
franka_sim:
  ros__parameters:
    mode: lockstep             # lockstep | realtime
    # panda: the arm as it behaves under the FCI (default); ideal: the URDF's links alone.
    # The plant sets armature, joint_damping, joint_friction and command_cutoff_hz; set
    # any of them here (or with kecbf run --set sim.NAME=VALUE) to override the plant's.
    #   panda, from MuJoCo Menagerie franka_fr3/fr3.xml ("identified in torque control"):
    #     armature        [0.195, 0.195, 0.195, 0.195, 0.074, 0.074, 0.074]  # [kg m^2]
    #     joint_damping   0.21 on every joint                               # [Nm s/rad]
    #     joint_friction  [1.137, 1.137, 1.137, 1.137, 0.763, 0.44, 0.248]  # [Nm] Coulomb
    #     command_cutoff_hz 100  # [Hz] libfranka's kDefaultCutoffFrequency
    #   ideal: all zero (MuJoCo's mass matrix = Pinocchio's, no friction, no low-pass)
    plant: panda
    friction_velocity: 0.02    # [rad/s] Coulomb friction fc tanh(dq / v): smooth near 0
    timestep: 0.001            # [s]
    integrator: rk4            # rk4 | euler | implicit | implicitfast
    home: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]  # [rad]
    torque_limits: [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]  # [Nm]
    torque_rate_limit: 1000.0  # [Nm/s], 0 = off
    command_timeout: 0.02      # [s] sim time, libfranka's 20 cycles
    lockstep_timeout: 0.5      # [s] wall time before a step's command counts as missed
    wrench_noise_std: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # [N, N, N, Nm, Nm, Nm]
    wrench_bias: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]       # [N, Nm]
    wrench_cutoff_hz: 0.0      # [Hz] low-pass of the estimate, 0 = off
