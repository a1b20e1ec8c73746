# impedance_controller: Cartesian impedance, the nominal input (paper's gains).
impedance_controller:
  ros__parameters:
    translational_stiffness: 200.0  # [N/m]
    translational_damping: 6.0      # [N s/m] (underdamped, as in the paper)
    rotational_stiffness: 10.0      # [Nm/rad]
    rotational_damping: 1.0         # [Nm s/rad]
    nullspace_stiffness: 2.0        # [Nm/rad]
    nullspace_damping: 0.5          # [Nm s/rad]
    enabled: true
    square_axis: "y"                # quoted: bare y is YAML for true
    square_step: 0.0                # [m], 0 = hold the home pose
    square_period: 0.0              # [s], 0 = a single step
    square_start: 0.5               # [s]
    # (0, 1]: each 1 ms cycle the equilibrium moves this fraction of the way to its target.
    # 0.005 = franka_ros' example impedance controllers (and the paper's); 1 = a true step.
    setpoint_filter: 0.005
