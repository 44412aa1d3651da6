"""relato_ros: the rclpy node and PointCloud2 conversions, thin over relato_core."""
