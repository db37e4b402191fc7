# CM3 pruned as in cm3_pruned_int8 (the same settings; half the conv MACs: Pascal's INT8 gains little, fewer MACs
# carry) in INT8 for the Drive PX2's discrete GPU (Pascal GP106, DP4A; FP16 is refused there), whose
# TensorRT is 4.x or 5.x. The board builds from the layer program (network.json/.weights/.ranges)
# with the kit's generated C++ builder; model.int8.onnx is the interpreter's INT8 stand-in whose
# accuracy the report measures (docs/targets.md, "The layer program").
#   cmsnet-export recipes/cm3_pruned_px2_dgpu_int8.yaml
#   cmsnet-export kit artifacts/cm3_pruned_px2_dgpu_int8 --out kit-px2-dgpu   # copy over: make && ./run.sh
name: cm3_pruned_px2_dgpu_int8
target: drive-px2-dgpu
model:
  checkpoint: ../artifacts/checkpoints/cm3.safetensors
  arrangement: CM3
data:
  root: null            # a Kamino root, or null for the built-in generated sample (said loudly)
  eval_split: test
steps:
  - remove: {softmax: argmax, dropout: true}
  # half the conv MACs, each group's ratio searched on val, the convs that lost inputs refit by
  # least squares: docs/pruning.md#how-much-to-prune-where-searched-prunemacs
  - prune: {macs: 0.5, importance: l1, round_to: 8, reconstruct: {}, search: {ratios: [0.25, 0.5, 0.75], frames: 4, split: val}}
  - finetune:
      cpu_minutes: 20     # the budget is what it costs: docs/pruning.md#recovery-finetune
      lr: 0.01            # with the warm-up and clipping: docs/pruning.md#the-learning-rate
      warmup_steps: 60
      max_grad_norm: 1.0
      targets: distill
      temperature: 2.0
      features: 1.0       # feature distillation at the 17 block outputs
      cutmix: 1.0         # the teacher labels crops with another crop's box pasted in
      precision: auto     # bf16 training passes where the CPU has native bf16, else fp32
      frames: {split: train, generated: 400}   # the unpruned network labels every frame
      val: {split: val, count: 8}   # KL to the unpruned network per epoch; the closest epoch is kept
      keep_best: true
  - fuse_bn: {}
  - export: {simplify: true}          # opset 9, static batch, legacy form, layer program: the target
  - quantize:
      calibration: {frames: 32, split: train, stratify: condition, method: mse, seed: 0}
      per_channel: true               # TensorRT 8's documented grid; per-tensor is scored beside it
      bias_correction: true           # into the FP32 biases the builder loads
report:
  latency: {iterations: 200, warmup: 20, batches: [1], threads: 2}
