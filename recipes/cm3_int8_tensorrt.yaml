# CM3 INT8 for TensorRT (Drive PX2 class targets): symmetric int8 activations and weights, QDQ
# with float weights behind Q/DQ pairs, static shapes; plus a native TensorRT calibration cache for
# the FP32 model, for TensorRT versions that build INT8 engines implicitly. The report gives the
# trtexec command lines. Latency here is ONNX Runtime on this CPU, not TensorRT.
name: cm3_int8_tensorrt
target: tensorrt-8.6
model:
  checkpoint: ../artifacts/checkpoints/cm3.safetensors
  arrangement: CM3
data:
  root: null
  eval_split: test
steps:
  - remove: {softmax: argmax, dropout: true}
  - fuse_bn: {}
  - export: {opset: 17, simplify: true, dynamic_batch: false}
  - quantize:
      calibration: {frames: 32, split: train, stratify: condition, method: mse, seed: 0}
      target: tensorrt
      tensorrt_calibration_cache: true
      tensorrt_version: "8.6.1"
report:
  latency: {iterations: 200, warmup: 20, batches: [1], threads: 2}
