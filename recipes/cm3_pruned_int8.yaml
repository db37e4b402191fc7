# CM3 with 40 % of its expansion, pyramid and projection channels pruned (conv MACs 3.82 → 2.28 G
# at 483×769), distilled back towards the unpruned network on the train split, then fused,
# exported and quantized exactly as cm3_int8 (the same budget, fitted on val and measured against
# this pruned network's own FP32 export; the report's reference is still the unpruned PyTorch CM3).
name: cm3_pruned_int8
target: onnxruntime-cpu
model:
  checkpoint: ../artifacts/checkpoints/cm3.safetensors
  arrangement: CM3
data:
  root: null            # a Kamino root, or null for the built-in generated sample (said loudly)
  eval_split: test
steps:
  - remove: {softmax: argmax, dropout: true}
  - prune: {ratio: 0.4, importance: l1, round_to: 8}
  - finetune:
      epochs: 12
      lr: 0.001           # 0.01 diverged (NaN at step 7 after recalibrate_bn; 0.003: loss 3.0 at step 30, 0.001: 0.88)
      targets: distill
      temperature: 2.0
      frames: {split: train}
      val: {split: val, count: 8}   # KL to the unpruned network per epoch; the closest epoch is kept
      keep_best: true
      recalibrate_bn: 16   # BN statistics re-estimated after pruning, before training: measured on CM3
                           # at ratio 0.4, val KL to the unpruned network 0.426 -> 0.244 (8 val frames)
  - fuse_bn: {}
  - export: {opset: 17, simplify: true, dynamic_batch: true}
  - quantize:
      calibration: {frames: 32, split: train, stratify: condition, method: mse, seed: 0}
      per_channel: true
      bias_correction: true
      target: onnxruntime
      accuracy: {split: val, max_miou_drop: 0.3, max_condition_drop: 1.5, min_pixel_agreement: 0.99, max_excluded: 60, batch: 6}
report:
  # as cm3_int8: timing stops once the speedup's 95 % interval is within ±3 %, at most 200 runs
  latency: {iterations: 200, stop: {ci: 0.95, rel_halfwidth: 0.03, min_runs: 50}, warmup: 20, batches: [1], threads: 2}
