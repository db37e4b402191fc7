# CM3 pruned as in cm3_pruned_int8, recovered with 400 more generated frames the unpruned network
# labels, in FP16 (weights and activations; float32 input/output kept), for GPU targets such as
# the Drive PX2's, where FP16 is the fast path and removed MACs count too. On this CPU ONNX Runtime
# runs FP16 slower than FP32 (the report says so). The extra frames, measured on the same network
# exported in FP32: test pixel agreement 96.32 -> 97.44 %, headline mIoU drop 6.67 -> 3.35 pp,
# fine-tune 9.8 -> 20.7 CPU min (docs/pruning.md); cm3_pruned_int8 keeps the shorter recovery,
# because with this one its INT8 budget is not met (a condition bound, docs/pruning.md).
name: cm3_pruned_fp16
target: tensorrt-10
model:
  checkpoint: ../artifacts/checkpoints/cm3.safetensors
  arrangement: CM3
data:
  root: null
  eval_split: test
steps:
  - remove: {softmax: argmax, dropout: true}
  - prune: {ratio: 0.4, importance: l1, round_to: 8}
  - finetune:
      epochs: 8
      lr: 0.001           # 0.01 diverged (NaN at step 7 after recalibrate_bn; 0.003: loss 3.0 at step 30, 0.001: 0.88)
      targets: distill
      temperature: 2.0
      frames: {split: train, generated: 400}   # 161 train + 400 generated frames per epoch
      val: {split: val, count: 8}
      keep_best: true
      recalibrate_bn: 16   # BN statistics re-estimated after pruning, before training: measured on CM3
                           # at ratio 0.4, val KL to the unpruned network 0.426 -> 0.244 (8 val frames)
  - fuse_bn: {}
  - export: {opset: 17, simplify: true, dynamic_batch: true}
  - fp16: {keep_io_types: true}
report:
  latency: {iterations: 200, iterations_batched: 50, warmup: 20, batches: [1, 4], threads: 2}
