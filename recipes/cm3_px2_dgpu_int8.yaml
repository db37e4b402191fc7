# CM3 in INT8 for the Drive PX2's discrete GPU (Pascal GP106: INT8 through DP4A; FP16 runs there at
# 1/64 of the FP32 rate and is refused), whose last software carries a TensorRT 5.x. The target
# writes what TensorRT 5's ONNX parser imports (opset 9, every bilinear resize as constant 1x1 convs,
# static batch; docs/targets.md) and builds INT8 implicitly: the board gets model.onnx and
# calibration.cache (header TRT-5105-EntropyCalibration2 by default; the kit's run.sh rewrites it to
# the board's TensorRT). model.int8.onnx is the Q/DQ stand-in with the same per-tensor ranges whose
# accuracy the report measures; no accuracy budget, bias correction or float nodes, since TensorRT
# picks each layer's precision itself and the board's engine would not have them.
#   cmsnet-export recipes/cm3_px2_dgpu_int8.yaml
#   cmsnet-export kit artifacts/cm3_px2_dgpu_int8 --out kit-px2-dgpu   # copy to the board, ./run.sh
name: cm3_px2_dgpu_int8
target: drive-px2-dgpu
model:
  checkpoint: ../artifacts/checkpoints/cm3.safetensors
  arrangement: CM3
data:
  root: null            # a Kamino root, or null for the built-in generated sample (said loudly)
  eval_split: test
steps:
  - remove: {softmax: argmax, dropout: true}
  - fuse_bn: {}
  - export: {simplify: true}          # opset 9, static batch, legacy form: set by the target
  - quantize:
      # the cache holds these ranges: per-tensor MSE (docs/targets.md measures this recipe; with
      # percentile 99.99 the stand-in lost 1.49 pp mIoU, 97.17 % agreement on the 73 test frames)
      calibration: {frames: 32, split: train, stratify: condition, method: mse, seed: 0}
      per_channel: true
report:
  latency: {iterations: 200, warmup: 20, batches: [1], threads: 2}
