"""The ROS 2 side, thin: message conversion, parameter tables, spinning, input matching,
and the filter and controller nodes."""
