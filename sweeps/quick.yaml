# The sweep mechanism in a few minutes on a 2-core CPU: CM3 in FP32 and in INT8 with two
# calibrations, all three from one shared FP32 export, built in parallel on local Ray and timed one
# at a time. Fewer eval frames and timing runs than the recipes (a demonstration, not a measurement
# to quote: the recipes' own settings are in recipes/).
#   cmsnet-export sweep sweeps/quick.yaml --max-miou-drop 1
name: quick
base: ../recipes/cm3_fp32.yaml
set:
  name: quick-cm3
  data.eval_frames: 12
  report.latency: {iterations: 100, iterations_batched: 20, warmup: 10, batches: [1, 4], threads: 2}
axes:
  steps.quantize:
    fp32: null
    int8_minmax: {calibration: {frames: 8, method: minmax}, per_channel: true}
    int8_percentile: {calibration: {frames: 8, method: percentile, percentile: 99.99}, per_channel: true}
