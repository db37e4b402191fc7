"""``calibration: {method: mse}`` picks the range whose int8 grid loses least, not min–max.

A silent fallback to min–max (the histogram calibrator it rides on returns min–max at its
100th percentile) would still quantize, so each test here knows the answer first: the tensor's
MSE-optimal range found by brute force over a fine grid, quantizing every calibration value as
the int8 graph will (scale, zero point, round half to even, clip), and asserts the range the code
picks is that optimum within one step of its own grid (:data:`MSE_GRID`: 2 % of the extreme) and
several steps from min–max. The tensor is ``image · C + D`` of a one-node-pair graph, with
continuous per-pixel constants and a few pixels scaled by 100: outliers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from cmsnet_export.quantization.calibration import MSE_GRID, FrameReader
from cmsnet_export.quantization.config import QuantizeConfig
from cmsnet_export.quantization.presets import resolve_preset
from cmsnet_export.quantization.quantizer import QdqQuantizer
from cmsnet_export.quantization.tensorrt import tensor_amax

STEP = float(MSE_GRID[1] - MSE_GRID[0])  # one step of the code's grid, a share of the extreme
assert abs(STEP - 0.02) < 1e-12


def _case(
    tmp_path: Path, size: int, frames: int, outliers: int, seed: int
) -> tuple[Path, onnx.ModelProto, np.ndarray, np.ndarray]:
    """The graph, its frames, and the tensor ``t`` it computes on them (every value)."""
    rng = np.random.default_rng(seed)
    shape = (1, 3, size, size)
    c = rng.laplace(0, 1.0, shape).astype(np.float32)
    d = rng.laplace(0, 0.5, shape).astype(np.float32)
    spots = rng.choice(c.size, outliers, replace=False)
    c.reshape(-1)[spots] = rng.choice([-100.0, 100.0], outliers)
    d.reshape(-1)[spots] = 0.0
    graph = helper.make_graph(
        [
            helper.make_node("Mul", ["image", "c"], ["m"], name="scale"),
            helper.make_node("Add", ["m", "d"], ["t"], name="shift"),
        ],
        "mse",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, list(shape))],
        [helper.make_tensor_value_info("t", TensorProto.FLOAT, list(shape))],
        [numpy_helper.from_array(c, "c"), numpy_helper.from_array(d, "d")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    path = tmp_path / "mse.onnx"
    onnx.save(model, str(path))
    images = rng.integers(0, 256, (frames, size, size, 3), dtype=np.uint8)
    # the float input the graph is fed: x / 127.5 − 1, NCHW
    x = images.transpose(0, 3, 1, 2).astype(np.float32) / np.float32(127.5) - np.float32(1.0)
    return path, model, images, (x * c + d).ravel()


def _mse(x: np.ndarray, low: np.ndarray, high: np.ndarray, qmin: int, qmax: int) -> np.ndarray:
    """Mean squared error of quantizing ``x`` over each range [low[i], high[i]] to the integer
    grid qmin…qmax as a QuantizeLinear → DequantizeLinear pair does."""
    out = np.empty(len(low))
    for start in range(0, len(low), 64):
        lo, hi = low[start : start + 64, None], high[start : start + 64, None]
        scale = ((hi - lo) / (qmax - qmin)).astype(np.float32)
        zero = np.rint(qmin - lo / scale).astype(np.float32)
        q = np.clip(np.rint(x[None, :] / scale) + zero, qmin, qmax)
        err = (q - zero) * scale - x[None, :]
        out[start : start + 64] = np.einsum("ij,ij->i", err, err) / x.size
    return out


def test_the_uint8_ranges_are_the_mse_optimum_not_min_max(tmp_path: Path) -> None:
    """The CPU presets' asymmetric uint8 grid, both ends searched: the quantizer's written
    graph quantizes ``t`` over the brute-force optimum (each end within one grid step, over a
    2-D grid twice as fine), two or more steps inside min–max."""
    _, model, images, x = _case(tmp_path, 64, 3, 3, seed=2)
    config = QuantizeConfig.model_validate({"calibration": {"method": "mse"}})
    preset = resolve_preset(config, 13)
    out = tmp_path / "int8.onnx"
    quantizer = QdqQuantizer(model, {}, FrameReader(model, images), preset, config, tmp_path, out)
    quantizer.quantize([])
    written = onnx.load(str(out))
    inits = {i.name: numpy_helper.to_array(i) for i in written.graph.initializer}
    # the Q/DQ pair on ``t``: the DequantizeLinear that writes the graph output
    (dq,) = [
        n for n in written.graph.node if n.op_type == "DequantizeLinear" and n.output[0] == "t"
    ]
    scale, zero = float(inits[dq.input[1]]), int(inits[dq.input[2]])
    assert inits[dq.input[2]].dtype == np.uint8
    low, high = -zero * scale, (255 - zero) * scale  # the range the graph quantizes over

    fine = np.arange(0.5, 1.0 + 1e-9, STEP / 2)
    los, his = (g.ravel() for g in np.meshgrid(fine * x.min(), fine * x.max()))
    errors = _mse(x, los, his, 0, 255)
    best = int(np.argmin(errors))
    minmax = _mse(x, np.array([x.min()]), np.array([x.max()]), 0, 255)[0]
    assert minmax > 1.05 * errors[best]  # the case matters: min–max loses 5 % more
    # each end of the written range within one grid step of the optimum's
    assert abs(low - los[best]) <= STEP * abs(x.min()), (low, los[best], x.min())
    assert abs(high - his[best]) <= STEP * x.max(), (high, his[best], x.max())
    # and not min–max: at least two grid steps inside it at one end
    inside = max((low - x.min()) / abs(x.min()), (x.max() - high) / x.max())
    assert inside >= 2 * STEP, (low, high, x.min(), x.max())
    chosen = _mse(x, np.array([low]), np.array([high]), 0, 255)[0]
    assert chosen <= 1.01 * errors[best]


def test_tensorrts_symmetric_range_is_far_below_the_extreme(tmp_path: Path) -> None:
    """TensorRT's symmetric amax (the implicit-INT8 cache's ranges): with 8 outlier values
    among 196,608, the optimum is about 0.7 of the largest |value|, and the code finds it
    within one grid step (the brute force steps a quarter as far)."""
    path, model, images, x = _case(tmp_path, 128, 4, 2, seed=0)
    config = QuantizeConfig.model_validate({"target": "tensorrt", "calibration": {"method": "mse"}})
    amax = tensor_amax(path, FrameReader(model, images), config.calibration, tmp_path)
    extreme = float(np.abs(x).max())
    fine = np.arange(0.1, 1.0 + 1e-9, STEP / 8) * extreme
    errors = _mse(x, -fine, fine, -127, 127)
    best = float(fine[np.argmin(errors)])
    assert best < 0.8 * extreme  # far below the extreme, or this would test nothing
    assert abs(amax["t"] - best) <= STEP * extreme, (amax["t"], best, extreme)
    assert amax["t"] < (1 - 5 * STEP) * extreme  # not min–max
    full = _mse(x, np.array([-extreme]), np.array([extreme]), -127, 127)[0]
    assert full > 1.2 * errors.min()


def _amax_and_extreme(tmp_path: Path, calibration: dict[str, str]) -> tuple[float, float]:
    """TensorRT's amax of ``t`` (the outlier case above) under ``calibration``, and max |t|."""
    path, model, images, x = _case(tmp_path, 128, 4, 2, seed=0)
    config = QuantizeConfig.model_validate({"target": "tensorrt", "calibration": calibration})
    amax = tensor_amax(path, FrameReader(model, images), config.calibration, tmp_path)
    return amax["t"], float(np.abs(x).max())


def test_minmax_is_what_the_mse_search_is_measured_against(tmp_path: Path) -> None:
    """The same tensor under ``method: minmax`` keeps the extremes: so the ranges above are
    the search's, not the calibrator's."""
    amax, extreme = _amax_and_extreme(tmp_path, {})
    assert abs(amax - extreme) <= 1e-4 * extreme


def test_the_entropy_range_clips_the_outliers(tmp_path: Path) -> None:
    """``method: entropy`` with onnxruntime's default histogram (128 bins for 128 quantized
    bins) silently returns min–max; with 1024 bins its KL search clips the 8 outliers, down to
    no less than 1/8 of the extreme (measured: 0.14 of it)."""
    amax, extreme = _amax_and_extreme(tmp_path, {"method": "entropy"})
    assert extreme / 8 <= amax <= extreme / 2, (amax, extreme)
