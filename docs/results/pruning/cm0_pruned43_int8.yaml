# A trial, not shipped: recipes/cm0_pruned_int8.yaml at 43 % of CM0's conv MACs (prune.macs 0.43)
# and a fixed 247 steps (what its CPU budget bought on an AVX2 EPYC), to price x1.8 on that CPU.
# Copy into recipes/ to run. Measured: docs/pruning.md#without-bf16-or-vnni-the-same-recipes-on-an-avx2-epyc-2026-12-25-twelfth-session
name: cm0_pruned43_int8
target: onnxruntime-cpu
model:
  checkpoint: ../artifacts/checkpoints/cm0.safetensors
  arrangement: CM0
data:
  root: null            # a Kamino root, or null for the built-in generated sample (said loudly)
  eval_split: test
steps:
  - remove: {softmax: argmax, dropout: true}
  # an OS8 forward pass costs 3× CM3's: the candidates are refit on 4 of the 16 frames
  - prune: {macs: 0.43, importance: l1, round_to: 8, reconstruct: {}, search: {ratios: [0.25, 0.5, 0.75], frames: 4, split: val, refit_frames: 4}}
  - finetune:
      steps: 247           # the AVX2 run's count at macs 0.5, fixed: load-independent
      lr: 0.01            # with the warm-up and clipping: docs/pruning.md#the-learning-rate
      warmup_steps: 60
      max_grad_norm: 1.0
      targets: distill
      temperature: 2.0
      features: 1.0       # feature distillation at the 17 block outputs
      frames: {split: train, generated: 400}   # the unpruned network labels every frame
      val: {split: val, count: 8}   # KL to the unpruned network per epoch; the closest epoch is kept
      keep_best: true
      cutmix: 1.0         # the teacher labels crops with another crop's box pasted in
      precision: auto     # bf16 where the CPU has it; convs its bf16 kernels get wrong in fp32
  - fuse_bn: {}
  - export: {opset: 17, simplify: true, dynamic_batch: true}
  - quantize:
      calibration: {frames: 32, split: train, stratify: condition, method: mse, seed: 0}
      per_channel: true
      bias_correction: true
      target: onnxruntime     # 7-bit weights: exact on every x86-64 CPU, VNNI or not
      accuracy: {split: val, max_miou_drop: 0.3, max_condition_drop: 1.5, min_pixel_agreement: 0.99, max_excluded: 60, batch: 6}
report:
  latency: {iterations: 200, stop: {ci: 0.95, rel_halfwidth: 0.03, min_runs: 50}, warmup: 20, batches: [1], threads: 2}
