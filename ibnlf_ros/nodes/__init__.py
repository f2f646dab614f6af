"""The ROS 2 nodes of the controller side: ``controller_node`` (the lifecycle controller),
``reference_node``, their message ``conversions``, and ``hotpath`` (the loop that serves the
hot topics outside rclpy's executor, and a clean stop)."""
