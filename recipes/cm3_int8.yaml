# CM3 in INT8 (QDQ, per-channel weights) for ONNX Runtime on the CPU, calibrated on Kamino frames.
# Exact removals and BN fusion first; the accuracy budget keeps the most sensitive tensors in
# float if the quantized model loses more than 0.3 pp mIoU.
name: cm3_int8
target: onnxruntime-cpu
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
      # mse: each tensor's range chosen by its own int8 error. Measured on the built-in sample
      # (AMD EPYC, AVX2), fully int8 against the float graph on the 50 val frames, 32 frames:
      # pixel agreement 99.31 % (percentile 99.99: 99.27 %, minmax: 99.16 %), mIoU drop 0.06 pp
      # (0.14, 0.23). 16 frames: 99.39 %, 0.07 pp, rain 1.42 pp (32: 0.99 pp), and the main job
      # 39 s shorter (calibration and bias correction scale with the frames)
      calibration: {frames: 16, split: train, stratify: condition, method: mse, seed: 0}
      per_channel: true
      # measured (val, fully int8, 32 frames): without bias correction the drop is 0.26 pp and
      # rain's 1.54 pp
      bias_correction: true
      # weights on 7 bits (the preset's default): exact on every x86-64 CPU, VNNI or not
      target: onnxruntime
      # the budget is the last resort: fully int8 holds it on val (above). On the previous
      # 240-frame sample, 99.5 %
      # agreement took 6 nodes in float (4 convs), which ran 16 % slower than the same graph
      # fully int8 (interleaved, 30 runs): the agreement bound is 99 %. No bound per condition
      # (min_condition_agreement): fully int8, rain is lowest on val at 99.33 %, and 99.5 % took
      # 24 nodes in float; at 99.3 % cm3_pruned_int8 (night 99.27 %) kept 6 (2026-12-22, AVX2)
      accuracy: {split: val, max_miou_drop: 0.3, max_condition_drop: 1.5, min_pixel_agreement: 0.99, max_excluded: 60, batch: 6}
report:
  # timing stops once the speedup's 95 % interval is within ±3 % (docs/timing.md), at most 200
  # runs of each (a noisy machine may not settle sooner: the report then says so); `iterations:
  # 500, stop: null` times exactly 500 as the thesis did; batches: [1, 4] adds batch 4
  latency: {iterations: 200, stop: {ci: 0.95, rel_halfwidth: 0.03, min_runs: 50}, warmup: 20, batches: [1], threads: 2}
