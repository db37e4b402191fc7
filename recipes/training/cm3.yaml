# Reference CM3 (OS16, GPP) trained from scratch on the built-in generated Kamino-format set.
# Reproduce: cmsnet-export train recipes/training/cm3.yaml
arrangement: CM3
input_size: [483, 769]        # frames are decoded at the model input size ...
augment:
  crop: [241, 385]            # ... and trained on random crops of it (scale 0.75–1.25)
data:
  root: null                  # built-in sample: generated, seed 0
  sample_frames: 300
  sample_seed: 0
output: ../../artifacts/checkpoints/cm3.safetensors
epochs: 80
batch_size: 4
lr: 0.007
momentum: 0.9
class_weights: median_frequency
class_weight_power: 0.25
val_every: 5
seed: 0
threads: 2
