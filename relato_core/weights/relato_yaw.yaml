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
  lr: 5.0e-05
  adam_betas:
  - 0.9
  - 0.98
  adam_eps: 1.0e-09
  train_yaw_range: 180.0
  train_tilt: 2.0
  train_noise: 0.02
  train_dropout: 0.1
  train_recentre: 0.5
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
iteration: 3900
meta:
  best: 0.6380265850386528
  skipped: 0
  rng:
    bit_generator: PCG64
    state:
      state: 219714430727075471489746979328160309426
      inc: 141594020766391051164819261345714058667
    has_uint32: 0
    uinteger: 2846080824
  train_pairs: 5207
  data:
  - ../shared/data/kitti_raw_drive_22frames:steps=1-12
  - ../shared/data/kitti_raw_drive_22frames:steps=1-12
  - ../shared/data/kitti_raw_drive_22frames:steps=1-12
  - synth:1600:sensor=hdl64+hdl32+vlp16+os0-32:speed=10:steps=1-10:frames=26:max_m=10.5
  - synth:1600:sensor=os1-64+os1-128+os2-128+os1-64-gen1:speed=6:steps=2-14:frames=26:max_m=10.5
  - synth:1600:sensor=hdl64+hdl32+vlp16+os0-32+os1-64+os1-128+os2-128+os1-64-gen1:rolling=1:speed=14:steps=1-7:frames=26:max_m=10.5
  minutes_this_run: 70.05102156400001
  threads: 1
  batch: 4
  world_size: 1
  frozen_encoder: false
  val_re_coarse: 0.4498490762486701
  val_te_coarse: 0.2505465716864513
  val_re_refined: 0.2769047517356152
  val_te_refined: 0.37389632081420227
