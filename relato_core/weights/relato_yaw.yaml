model:
  variant: yaw
  weights: default
  device: cpu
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
  top_k: 128
  denoise_neighbours: 15
  similarity: cosine
  temperature: 0.05
  loss_lambda: 0.4
  threads: 0
  middle_radius: 0.8
  decoder_dim: 32
  trans_loss_scale: 10.0
  corr_loss: true
  corr_weight: 1.0
  denoise_weight: 3.0
  corr_distance: 2.0
  refine_corr_distance: 1.5
  consistency_sigma: 1.0
  robust_iterations: 2
  robust_inlier: 1.0
  hypotheses: 2
  hypothesis_inlier: 1.5
  lr: 0.00015
  adam_betas:
  - 0.9
  - 0.98
  adam_eps: 1.0e-09
  train_yaw_range: 180.0
  train_tilt: 2.0
  train_noise: 0.02
  train_dropout: 0.1
  train_recentre: 0.5
  iterations: 1
  iterate_min_translation: 1.0
preprocess:
  min_range: 2.0
  max_range: 60.0
  voxel_size: 0.3
  num_random: 7168
  num_points: 1024
  refine_voxel_size: 0.5
  seed: 0
iteration: 567
meta:
  best: 0.7883523575409639
  skipped: 0
  rng:
    bit_generator: PCG64
    state:
      state: 196454579622480821448195994643308293571
      inc: 194290289479364712180083596243593368443
    has_uint32: 0
    uinteger: 3522469443
  train_pairs: 3004
  data:
  - /work/runs-train/cache_1to10m.npz
  minutes_this_run: 15.32879672471667
  threads: 1
  batch: 4
  world_size: 1
  val_re_coarse: 0.3647938031351424
  val_te_coarse: 0.22209059592487052
  val_re_refined: 0.47304855887974395
  val_te_refined: 0.31530379866121994
