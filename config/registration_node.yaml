# Parameters of registration_node (`--ros-args --params-file config/registration_node.yaml`).
# Names are the sections and fields of relato_core/config.py (`node.odom_frame`, ...); every
# default lives there and only there. The full table: `python -m relato_ros.parameters`.
# Set here what a robot must set; anything not listed keeps the config's default.
registration_node:
  ros__parameters:
    node:
      odom_frame: odom
      base_frame: base_link
      # The sensor's pose in base_frame, [x, y, z, roll, pitch, yaw] (m, rad), used when the
      # clouds' frame_id differs from base_frame and TF has no mounting (or tf2_ros is absent).
      sensor_extrinsic: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      # false: SensorDataQoS (live drivers); true: reliable (bag replays).
      reliable_qos: false
      # 'skip' or 'constant_velocity' when a registration is not trusted.
      on_failure: skip
    deskew:
      # Motion compensation before registration: each point moved to the scan's stamp with the
      # last constant-velocity motion (false: scans registered as they arrive).
      enabled: true
      # 'auto' / 'field': the cloud's per-point time (Ouster t, Velodyne time, Hesai timestamp,
      # Livox offset_time; 'field' warns when a cloud has none); 'azimuth': from the azimuth.
      source: auto
