# The paper's reward model (§3.3): ResNet-50 flow encoder with a 2-channel first conv on 224x224
# random crops, a Transformer music encoder over m[t-60 : t+60], Linear-GELU-Linear heads, 512-d
# h and z. The training section is for a GPU; on a CPU use it only for short runs (--steps).
model:
  flow_encoder: resnet50
  input_size: 224
  flow_gain: 100.0
  window: 60
  d_model: 512
  n_layers: 4
  n_heads: 8
  ff_dim: 2048
  dropout: 0.1
  embed_dim: 512
  head_hidden: 512
train:
  steps: 100000
  batch_size: 256
  lr: 1.0e-4
  weight_decay: 0.05
  warmup_steps: 2000
  crop_min: 0.7
  checkpoint_every: 2000
  eval_every: 2000
