# kecbf_filter: the kinetic-energy CBF safety filter (see README, "The safety filter node").
kecbf_filter:
  ros__parameters:
    gamma: 10.0                # [1/s] > 0, alpha(h) = gamma h
    k_max: 1.0                 # [J] >= 0
    enabled: true              # false = pass-through, status still published
    interaction_aware: false   # use the external wrench estimate
    external_input: wrench     # aware source: wrench (J^T F) | joint_torques
    solver: closed_form        # closed_form | osqp
    torque_limits: [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]       # [Nm] > 0
    # [rad/s^2] >= 0, 0 = off. The node's default is the paper's [18, 9, 12, 15, 18, 24, 24],
    # meant for the real robot's noisy velocities; the sim's are exact, and its step responses
    # accelerate faster than that, so the limiter would make the filter see a lagging energy.
    velocity_rate_limit: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    state_timeout: 0.01        # [s] > 0
    nominal_timeout: 0.01      # [s] > 0
    # read-only: what makes a command. nominal = one per nominal torque, from the state it
    # answers (lockstep runs do not depend on arrival order); state = one per joint state at
    # once, with the newest nominal of that state or an earlier one, within nominal_timeout
    # (the controller leaves the robot's loop, its torque acts one cycle later; `kecbf run
    # --mode realtime` uses it).
    command_trigger: nominal
    gravity_compensated: true  # read-only: the robot (FCI) compensates gravity
    # read-only [kg m^2]: reflected rotor inertia added to D(q). 0 = the links' energy, the
    # paper's K (what sim/ground_truth's kinetic_energy is). Set it to the rotors' values
    # (the sim's panda plant: 0.195 x4, 0.074 x3) to bound the energy including the rotors.
    armature: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # [s] in [0, 1]: how late the command acts after the state it answers; the condition is
    # imposed at the state predicted then. 0 = no delay assumed (lockstep, or a filter
    # inside the robot's cycle). In realtime, the stack's measured latency (summary.json).
    command_delay: 0.0
    # the discrete-time condition over each torque's hold (control_period): holds K_max on
    # light links and at high gamma where the continuous-time one overshoots (README).
    # false together with command_delay 0 and rate_limit_condition false = the paper's
    # filter, bit for bit.
    hold_condition: true
    control_period: 0.001      # [s] the robot's cycle (1 kHz FCI)
    # the condition for the torque as the robot applies it, limited to
    # robot_torque_rate_limit (1000 Nm/s, the FCI's) from the one before, counting what a
    # pushing torque adds while the limit ramps it down: holds K_max in every case of the
    # K_max x gamma sweep where the hold condition alone overshoots (README, "A
    # rate-limited robot").
    rate_limit_condition: true
    # contact energy (README, "Contact energy"): URDF frames whose contact energy is
    # limited, each with an energy limit [J] or an ISO/TS 15066 body region (one list or
    # the other, one entry per frame); contact_reduced_mass: ISO's reduced mass with the
    # region's human mass. kecbf/human_point (PointStamped, panda_link0) aims the rows at a
    # person while fresh (human_point_timeout [s]), else along each point's motion.
    contact_frames: []
    contact_energy_limits: []
    contact_body_regions: []
    contact_reduced_mass: false
    # [Nm] per joint: unmodelled joint torque (friction) the contact rows hold against in the
    # worst case; the Panda's Coulomb friction (0 for a frictionless arm, e.g. plant ideal)
    contact_torque_uncertainty: [1.137, 1.137, 1.137, 1.137, 0.763, 0.44, 0.248]
    human_point_timeout: 0.5
