# CM0 in INT8 (QDQ, per-channel weights) for ONNX Runtime on the CPU, calibrated on Kamino frames.
# Exact removals and BN fusion first; quantized as cm3_int8 (per-tensor MSE ranges, bias
# correction, 7-bit weights); the accuracy budget, the last resort, keeps the most sensitive
# tensors in float if the quantized model loses more than 0.3 pp mIoU (1.5 pp on any one
# condition) or labels fewer than 99 % of pixels as the float model does.
name: cm0_int8
target: onnxruntime-cpu
model:
  checkpoint: ../artifacts/checkpoints/cm0.safetensors
  arrangement: CM0
data:
  root: null            # a Kamino root, or null for the built-in generated sample (said loudly)
  eval_split: test
steps:
  - remove: {softmax: argmax, dropout: true}
  - fuse_bn: {}
  - export: {opset: 17, simplify: true, dynamic_batch: true}
  - quantize:
      calibration: {frames: 32, split: train, stratify: condition, method: mse, seed: 0}
      per_channel: true
      bias_correction: true
      target: onnxruntime     # 7-bit weights: exact on every x86-64 CPU, VNNI or not
      accuracy: {split: val, max_miou_drop: 0.3, max_condition_drop: 1.5, min_pixel_agreement: 0.99, max_excluded: 60, batch: 6}
report:
  # as cm3_int8: timing stops once the speedup's 95 % interval is within ±3 %, at most 200 runs
  latency: {iterations: 200, stop: {ci: 0.95, rel_halfwidth: 0.03, min_runs: 50}, warmup: 20, batches: [1], threads: 2}
