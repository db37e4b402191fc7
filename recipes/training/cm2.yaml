# CM2 (OS8, ASPP): the MobileNetV2 backbone of the shipped CM0 checkpoint, its own head
# trained from scratch for 2 epochs on the built-in generated set (the backbone tensors have the same
# shapes in every arrangement; the head's do not). A short schedule to give the zoo sweep a trained
# network per arrangement on a 2-core CPU, not the thesis's schedule: the sidecar's history says
# where it stood. Reproduce: cmsnet-export train recipes/training/cm2.yaml
arrangement: CM2
input_size: [483, 769]
augment:
  crop: [241, 385]
data:
  root: null
  sample_frames: 300
  sample_seed: 0
init: ../../artifacts/checkpoints/cm0.safetensors
init_from: backbone
output: ../../artifacts/checkpoints/cm2.safetensors
epochs: 2
batch_size: 4
lr: 0.005
momentum: 0.9
class_weights: median_frequency
class_weight_power: 0.25
val_every: 2
seed: 0
threads: 2
