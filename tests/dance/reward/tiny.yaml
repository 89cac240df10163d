# A reward model small enough to train a few hundred steps in about a minute in the tests.
model:
  flow_encoder: cnn
  input_size: 32
  cnn_channels: [8, 16, 32, 64]
  window: 32
  music_patch: 5
  d_model: 32
  n_layers: 1
  n_heads: 2
  ff_dim: 64
  dropout: 0.0
  embed_dim: 64
  head_hidden: 64
train:
  steps: 400
  batch_size: 64
  times_per_clip: 32
  lr: 2.0e-3
  warmup_steps: 30
  log_every: 50
  checkpoint_every: 100
  eval_every: 0
