# franka_sim: MuJoCo Panda playing the Franka Control Interface.
franka_sim:
  ros__parameters:
    mode: lockstep             # lockstep | realtime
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
