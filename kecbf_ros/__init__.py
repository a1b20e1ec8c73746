"""kecbf_ros: a kinetic-energy control barrier function safety filter for torque-controlled arms.

Califano, Logmans, Roozing, "Limiting Kinetic Energy through Control Barrier Functions:
Analysis and Experimental Validation". Layers, each importing only from those above it
in this list: ``errors``/``contract``/``paths``, ``environment``/``param_table``
(definitions), ``core`` (the math, no rclpy), ``ros`` (messages, parameters, nodes), ``bags``,
``offline`` (tools on a bag), ``bringup`` (the stack), ``cli``/``docs`` (docs/layout.md).
"""

__version__ = "0.1.0"
