"""The math, no rclpy: the energy filter, its OSQP problem, the hold-interval condition and
delay predictor, the Pinocchio arm model, the impedance law."""
