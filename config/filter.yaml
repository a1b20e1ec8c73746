# kecbf_filter as the simulated stack runs it (kecbf run): the node's defaults
# (docs/nodes.md) except what is below. On a real robot start the node without this file,
# or with a file of your own (`kecbf param dump /kecbf_filter` prints every value).
kecbf_filter:
  ros__parameters:
    # [rad/s^2] off: the sim's velocities are exact, and its 40 cm step accelerates the
    # joints beyond the paper's bounds (meant for a real robot's noisy velocities), which
    # would make the filter see a lagging energy (docs/method.md)
    velocity_rate_limit: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
