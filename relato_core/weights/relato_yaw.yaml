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
  refinement: local
  refine_neighbours: 8
  refine_source: dense
  similarity: cosine
  temperature: 0.05
  loss_lambda: 0.4
  threads: 0
  middle_radius: 0.8
  decoder_dim: 32
  trans_loss_scale: 10.0
  corr_loss: true
  corr_weight: 1.0
  denoise_weight: 1.0
  corr_distance: 2.0
  refine_corr_distance: 1.0
  consistency_sigma: 1.0
  robust_iterations: 2
  robust_inlier: 1.0
  hypotheses: 2
  hypothesis_inlier: 1.5
  lr: 0.0005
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
iteration: 349
meta:
  best: 0.42816613643858537
  skipped: 0
  train_pairs: 3004
  data:
  - /work/runs-train/cache_1to10m.npz
  minutes_this_run: 2.5540243398166544
  threads: 1
  batch: 4
  world_size: 1
  frozen_encoder: true
  val_re_coarse: 0.43037377721697534
  val_te_coarse: 0.24621213512046164
  val_re_refined: 0.25131642853468594
  val_te_refined: 0.20178393180556353
  init: relato_core/weights/relato_yaw.pt (issue 15 run 2 step 567), encoder frozen;
    the new local head + decoder trained 349 steps
