model:
  variant: paper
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
  similarity: dot
  temperature: 1.0
  loss_lambda: 0.6
  threads: 0
  middle_radius: 0.8
  decoder_dim: 32
  trans_loss_scale: 10.0
  corr_loss: false
  corr_weight: 1.0
  denoise_weight: 1.0
  corr_distance: 2.0
  refine_corr_distance: 3.0
  consistency_sigma: 0.0
  robust_iterations: 0
  robust_inlier: 1.0
  hypotheses: 2
  hypothesis_inlier: 1.5
  lr: 0.0005
  adam_betas:
  - 0.9
  - 0.98
  adam_eps: 1.0e-09
  train_yaw_range: 45.0
  train_tilt: 2.0
  train_noise: 0.02
  train_dropout: 0.1
  train_recentre: 0.0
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
  fps: quick
iteration: 2726
meta:
  best: 3.381147259394446
  skipped: 0
  rng:
    bit_generator: PCG64
    state:
      state: 120936946450110799006280855166182652154
      inc: 121863417007658695389390353187995180015
    has_uint32: 0
    uinteger: 2838639156
  train_pairs: 3004
  data:
  - /work/runs-train/cache_1to10m.npz
  minutes_this_run: 61.09922436561668
  threads: 1
  batch: 4
  world_size: 1
  val_re_coarse: 1.752644602813772
  val_te_coarse: 1.5603648176081217
  val_re_refined: 1.7886680823772654
  val_te_refined: 1.5924791770171804
