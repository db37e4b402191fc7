# CM3 in INT8 (QDQ, per-channel weights) for ONNX Runtime on the CPU, calibrated on Kamino frames.
# Exact removals and BN fusion first; the accuracy budget keeps the most sensitive tensors in
# float if the quantized model loses more than 0.3 pp mIoU.
name: cm3_int8
model:
  checkpoint: ../artifacts/checkpoints/cm3.safetensors
  arrangement: CM3
data:
  root: null            # a Kamino root, or null for the built-in generated sample (said loudly)
  eval_split: test
steps:
  - remove: {softmax: argmax, dropout: true}
  - fuse_bn: {}
  - export: {opset: 17, simplify: true, dynamic_batch: true}
  - quantize:
      # percentile 99.99 (not minmax): measured, ONNX Runtime and OpenVINO then agree on 99.55 % of pixels
      # (`check`, 8 frames) instead of 99.41 %, at the same speed (README, Runtimes compared)
      calibration: {frames: 32, split: train, stratify: condition, method: percentile, percentile: 99.99, seed: 0}
      per_channel: true
      bias_correction: true   # measured: with percentile calibration, same budget and speed either way (benchmarks/quantization.py)
      target: onnxruntime
      # fitted on the 31 val frames (reported on the 48 test frames). A 0.6 pp bound on any one
      # condition (13 day frames) held only with 54 nodes in float, and that artefact ran slower
      # than FP32 (81-91 vs 65-77 ms, bench, same machine): the per-condition bound is 1.5 pp,
      # the overall 0.3 pp and the 99.5 % agreement stay
      accuracy: {split: val, max_miou_drop: 0.3, max_condition_drop: 1.5, min_pixel_agreement: 0.995, max_excluded: 60, batch: 6}
report:
  # timing stops once the speedup's 95 % interval is within ±3 % (docs/timing.md), at most 500
  # runs of each; `stop: null` times exactly 500 as the thesis did; batches: [1, 4] adds batch 4
  latency: {iterations: 500, stop: {ci: 0.95, rel_halfwidth: 0.03, min_runs: 50}, warmup: 20, batches: [1], threads: 2}
