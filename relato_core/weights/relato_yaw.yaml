model:
  variant: yaw
  weights: default
  device: cpu
  top_k: 128
  threads: 0
  consistency_sigma: 1.0
  robust_iterations: 2
  robust_inlier: 1.0
  hypotheses: 2
  hypothesis_inlier: 1.5
  iterations: 1
  iterate_min_translation: 1.0
  engine: eager
architecture:
  scale_to: 2.0
  rescale_range: 60.0
  fps_points:
  - 512
  - 256
  radii:
  - 0.1
  - 0.2
  - 0.4
  max_neighbours: 16
  widths:
  - 32
  - 48
  - 64
  attn_groups: 8
  middle_points: 128
  middle_radius: 0.8
  denoise_neighbours: 15
  decoder_dim: 32
  refinement: local
  refine_neighbours: 8
  refine_source: dense
  similarity: cosine
  temperature: 0.05
training:
  loss_lambda: 0.4
  trans_loss_scale: 10.0
  corr_loss: true
  corr_weight: 1.0
  denoise_weight: 1.0
  corr_distance: 2.0
  refine_corr_distance: 1.0
  lr: 8.0e-05
  adam_betas:
  - 0.9
  - 0.98
  adam_eps: 1.0e-09
  train_yaw_range: 180.0
  train_tilt: 2.0
  train_noise: 0.02
  train_dropout: 0.1
  train_recentre: 0.5
  train_recentre_range:
  - 0.3
  - 1.0
preprocess:
  min_range: 2.0
  max_range: 60.0
  voxel_size: 0.3
  num_random: 7168
  num_points: 1024
  refine_voxel_size: 0.5
  seed: 0
  fps: quick
  adaptive: true
  near_fraction: 0.01
  min_range_floor: 0.3
  min_refine_points: 3000
  ground: remove
  ground_above: 0.25
iteration: 4771
meta:
  best: 1.4400598964308176
  skipped: 0
  rng:
    bit_generator: PCG64
    state:
      state: 120225538806084862162279374278664341041
      inc: 309141390015141504862174807861076180645
    has_uint32: 0
    uinteger: 3246529949
  train_pairs: 8147
  data:
  - ../shared/data/kitti_raw_drive_22frames:steps=1-12
  - ../shared/data/kitti_raw_drive_22frames:steps=1-12
  - ../shared/data/kitti_raw_drive_22frames:steps=1-12
  - synth:1600:sensor=hdl64+hdl32+vlp16+os0-32:speed=10:steps=1-10:frames=26:max_m=10.5
  - synth:1600:sensor=os1-64+os1-128+os2-128+os1-64-gen1:speed=6:steps=2-14:frames=26:max_m=10.5
  - synth:1600:sensor=hdl64+hdl32+vlp16+os0-32+os1-64+os1-128+os2-128+os1-64-gen1:rolling=1:speed=14:steps=1-7:frames=26:max_m=10.5
  - synth:2000:scene=building:sensor=os0-64+os1-64+os0-32+os1-128+vlp16+hdl32+os0-128+os2-128:hz=2:steps=2-13:frames=30:offset=200:max_m=9.5
  - synth:800:scene=building:sensor=os0-64+os1-64-gen1+hdl64:rolling=1:hz=2:steps=2-13:frames=30:offset=200:max_m=9.5
  minutes_this_run: 80.05730660885001
  threads: 1
  batch: 4
  world_size: 1
  frozen_encoder: false
  val_re_coarse: 2.816629943177352
  val_te_coarse: 0.2600315471614597
  val_re_refined: 2.397615816405027
  val_te_refined: 0.23160060938310306
  run:
    trajectories: ../shared/data/kitti_odometry_00/poses
    val_data: a cache of the two specs in meta.val_data
    steps: 1,5,10
    minutes: 80.0
    iters: 0
    lr: 8.0e-05
    lr_final: 5.0e-06
    warmup: 50
    yaw_ramp: 0.5
    init: relato_core/weights/relato_yaw.pt (the street weights of 423c4e1)
    dtype: float32
    seed: 21
    variants: 4
    clip: 10.0
    resume: false
  val_data: synth:40:sensor=hdl64+os1-64:speed=10:steps=1+5+10:frames=20 + synth:40:scene=building:sensor=os0-64+os1-128:hz=2:steps=4+12:frames=20:offset=150
    (seed 7919, one cache)
