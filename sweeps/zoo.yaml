# The model zoo, CM0-CM8, each in FP32 and in cm3_int8's INT8 (recipes/cm3_int8.yaml: the same
# calibration and the same accuracy budget, fitted on val), plus the pruned CM3 variants run as
# their own recipes are written. The checkpoints are artifacts/checkpoints/cm*.safetensors
# (recipes/training/ says how each was trained). Timing: 100 batch-1 runs per variant and per
# PyTorch reference instead of the recipes' 500 + batch 4: all 20 variants took 51 min on this
# 2-core CPU (local Ray); docs/sweeps.md's zoo table is this file's run.
#   cmsnet-export sweep sweeps/zoo.yaml --min-fps 20 --max-miou-drop 0.3
name: zoo
base: ../recipes/cm3_fp32.yaml
set:
  name: zoo
  report.latency: {iterations: 100, iterations_batched: 20, warmup: 10, batches: [1], threads: 2}
axes:
  model:
    cm0: {checkpoint: ../artifacts/checkpoints/cm0.safetensors, arrangement: CM0}
    cm1: {checkpoint: ../artifacts/checkpoints/cm1.safetensors, arrangement: CM1}
    cm2: {checkpoint: ../artifacts/checkpoints/cm2.safetensors, arrangement: CM2}
    cm3: {checkpoint: ../artifacts/checkpoints/cm3.safetensors, arrangement: CM3}
    cm4: {checkpoint: ../artifacts/checkpoints/cm4.safetensors, arrangement: CM4}
    cm5: {checkpoint: ../artifacts/checkpoints/cm5.safetensors, arrangement: CM5}
    cm6: {checkpoint: ../artifacts/checkpoints/cm6.safetensors, arrangement: CM6}
    cm7: {checkpoint: ../artifacts/checkpoints/cm7.safetensors, arrangement: CM7}
    cm8: {checkpoint: ../artifacts/checkpoints/cm8.safetensors, arrangement: CM8}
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
