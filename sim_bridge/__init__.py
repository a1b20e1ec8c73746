"""sim_bridge: a MuJoCo Panda that plays the Franka Control Interface (FCI) over ROS 2.

``panda_sim`` and ``disturbances`` are the plant (no rclpy); ``sim_node`` is the node."""
