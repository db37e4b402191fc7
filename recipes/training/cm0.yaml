# Reference CM0 (OS8, GPP): CM3's trained weights at output stride 8, fine-tuned there.
# CM0 and CM3 share every tensor shape, so CM3's training is a valid initialisation; this halves
# the CPU time CM0 needs. Reproduce: cmsnet-export train recipes/training/cm0.yaml
arrangement: CM0
input_size: [483, 769]
augment:
  crop: [241, 385]
data:
  root: null
  sample_frames: 300
  sample_seed: 0
init: ../../artifacts/checkpoints/cm3.safetensors
output: ../../artifacts/checkpoints/cm0.safetensors
epochs: 6
batch_size: 4
lr: 0.003
momentum: 0.9
class_weights: median_frequency
class_weight_power: 0.25
val_every: 5
seed: 0
