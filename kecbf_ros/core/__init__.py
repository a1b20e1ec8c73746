"""The math, no rclpy: the energy filter, its OSQP problem, the hold-interval condition and
delay predictor, the Pinocchio arm model, the impedance law.

Products on the per-step paths (here and in the sim) are written ``a.dot(b)``, not
``a @ b``: numpy makes the same BLAS call for both (the same numbers to the last bit,
test_linalg), and ``@``'s ufunc machinery makes it cost more than twice as much on 7-vectors."""
