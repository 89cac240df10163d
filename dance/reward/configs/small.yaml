# A CPU-sized reward model: a compact CNN on 64x64 flows and a 2-layer, 128-wide Transformer over
# the same +-60-frame music window cut into 11 tokens of 11 frames (per-frame tokens make the music
# side ~45x slower to train on a CPU), projected to the same 512-d h and z as the paper config (the
# RL observation is h^m). Trained in minutes on two CPU cores.
model:
  flow_encoder: cnn
  input_size: 64
  flow_gain: 100.0
  cnn_channels: [16, 32, 64, 128]
  window: 60
  # Each music window's onset, MFCC and chroma standardised over its own frames: recorded songs'
  # timbre sits a full std away from the synthetic training songs'. With the per-dataset
  # standardisation alone, scripted CartPole dances on real songs earned more for holding still
  # than for moving on the beats (the README's "Dancing to real songs").
  music_norm: window
  music_patch: 11
  d_model: 128
  n_layers: 2
  n_heads: 4
  ff_dim: 256
  dropout: 0.1
  embed_dim: 512
  head_hidden: 512
train:
  steps: 2000
  batch_size: 128
  lr: 1.0e-3
  weight_decay: 0.05
  warmup_steps: 150
  crop_min: 0.7
  # 8 clips x 16 frames per batch: most negatives are other times of the same clip, which only
  # timing tells apart; the other clips keep song identity in play for retrieval.
  times_per_clip: 16
  timbre_dropout: 0.3
  # Each clip played 0.8-1.25x as fast (music resampled, flow scaled): the training songs span
  # few tempos. On the 12-song corpus this raised the held-out timing AUC from 0.84 to 0.86.
  tempo_stretch: 1.25
  checkpoint_every: 250
  eval_every: 500
