# Parameters of registration_node (`--ros-args --params-file config/registration_node.yaml`).
# Generated from relato_core/config.py (`python -m relato_ros.parameters --yaml`; a test checks
# that it is): the values are the defaults, the comments the config's. Change here what your
# robot needs; every other parameter, with its default: `python -m relato_ros.parameters`.
# A name that is not a parameter stops the node with the closest valid one.
registration_node:
  ros__parameters:
    node:
      # frame of the published pose (the base at the first scan)
      odom_frame: odom
      # child frame of the published pose (the vehicle)
      base_frame: base_link
      # TF odom_frame -> base_frame on /tf with each odometry (REP 105)
      publish_tf: true
      # publish base_frame -> odom_frame instead (map -> odom owner)
      invert_tf: false
      # False: SensorDataQoS (drivers); True: reliable (bag replay)
      reliable_qos: false
      # depth of the 'points' subscription
      queue_depth: 5
      # scans awaiting the worker, oldest first (a full backlog drops its oldest)
      backlog: 4
      # base_frame <- sensor extrinsic [x, y, z, roll, pitch, yaw] (m, rad); used when TF has none
      sensor_extrinsic: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      # look the mounting up in TF (/tf_static) first
      use_tf_extrinsic: true
      # 'skip' (keep previous reference) | 'constant_velocity'
      on_failure: skip
      # inflation of the covariance for a held guess
      failure_covariance_scale: 100.0
      # s; a scan older than this when picked up is dropped
      max_scan_age: 0.5
      # then the reference is replaced by the current scan
      max_consecutive_failures: 5
      # s; period of /diagnostics
      diagnostics_period: 1.0
    deskew:
      # False: scans are registered as they arrive
      enabled: true
      # 'auto' | 'field' (the time field; warns without) | 'azimuth'
      source: auto
      # s; times outside +/- this of the stamp (or spread wider): no deskew
      max_span: 1.0
      # s per revolution for source 'azimuth' (clockwise, from -x)
      azimuth_period: 0.1
      # a deskewed scan is tracked 3-5 times (its own motion, the sweep's two halves): above this;
      # many points, every k-th point (firing order) is kept for it (0: all; HDL-64E ~120k)
      max_points: 40000
