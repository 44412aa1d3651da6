"""relato_core: the ReLaTo network, geometry, data and the Registrar facade (no ROS)."""
