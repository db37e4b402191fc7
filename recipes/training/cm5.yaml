# CM5 (OS16, ASPP): the MobileNetV2 backbone of the shipped CM3 checkpoint, its own head
# trained from scratch for 8 epochs on the built-in generated set (the backbone tensors have the same
# shapes in every arrangement; the head's do not). A short schedule to give the zoo sweep a trained
# network per arrangement on a 2-core CPU, not the thesis's schedule: the sidecar's history says
# where it stood. Reproduce: cmsnet-export train recipes/training/cm5.yaml
arrangement: CM5
input_size: [483, 769]
augment:
  crop: [241, 385]
data:
  root: null
  sample_frames: 300
  sample_seed: 0
init: ../../artifacts/checkpoints/cm3.safetensors
init_from: backbone
output: ../../artifacts/checkpoints/cm5.safetensors
epochs: 8
batch_size: 4
lr: 0.005
momentum: 0.9
class_weights: median_frequency
class_weight_power: 0.25
val_every: 4
seed: 0
threads: 2
