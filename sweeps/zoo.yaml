# The model zoo in FP32 and INT8, plus the pruned CM3 variants (their own recipes, run as written).
#   cmsnet-export sweep sweeps/zoo.yaml --min-fps 20 --max-miou-drop 0.3
# Only CM0 and CM3 have trained checkpoints in artifacts/checkpoints; CM1, CM2 and CM4-CM8 are not
# shipped yet (train them with `cmsnet-export train`, then add them to the model axis below as
#   cm1: {checkpoint: ../artifacts/checkpoints/cm1.safetensors, arrangement: CM1}).
# The INT8 step is cm3_int8's (recipes/cm3_int8.yaml) for every arrangement.
name: zoo
base: ../recipes/cm3_fp32.yaml
set:
  name: zoo
axes:
  model:
    cm0: {checkpoint: ../artifacts/checkpoints/cm0.safetensors, arrangement: CM0}
    cm3: {checkpoint: ../artifacts/checkpoints/cm3.safetensors, arrangement: CM3}
  steps.quantize:
    fp32: null
    int8:
      calibration: {frames: 32, split: train, stratify: condition, method: percentile, percentile: 99.99, seed: 0}
      per_channel: true
      bias_correction: true
      target: onnxruntime
      accuracy: {split: val, max_miou_drop: 0.3, max_condition_drop: 1.5, min_pixel_agreement: 0.995, max_excluded: 60, batch: 6}
recipes:
  - ../recipes/cm3_pruned_int8.yaml
  - ../recipes/cm3_pruned_fp16.yaml
