"""An INT8 artefact computes the network its QDQ graph describes on whatever x86-64 CPU runs it.

On CPUs without VNNI, ONNX Runtime's u8×s8 kernels add pairs of products in 16 bits and
saturate on 8-bit weights: the same file then computes another network than on a VNNI CPU. The
default presets store 7-bit weights, which cannot saturate. Checked on the shipped, trained CM3
(a random network's activations rarely reach the saturating sums), at a quarter of its input size:
ONNX Runtime's output of every int8 conv against exact integer arithmetic of its Q/DQ.
"""

from __future__ import annotations

import importlib.util
import json
import logging
from pathlib import Path

import numpy as np
import onnx
import pytest
from conftest import shipped_cm3_at, write_recipe

from cmsnet_export.artefact_metadata import read_metadata
from cmsnet_export.bench import cpu_isa
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.data.synth import generate
from cmsnet_export.quantization.exactness import check_int8_exactness, int8_convs
from cmsnet_export.quantization.weights import WeightGrid

HAS_OPENVINO = importlib.util.find_spec("openvino") is not None
QUARTER = (121, 193)
EXACT = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The shipped CM3 at ``QUARTER`` quantized four ways: the default preset, 8-bit weights
    (uint8 and int8 activations), and the default with a float island in the backbone."""
    base = tmp_path_factory.mktemp("isa")
    checkpoint = shipped_cm3_at(QUARTER, base)
    data = generate(base / "tree", frames=12, seed=5, size=QUARTER, progress=False)
    out = {"data": data}
    variants = {
        "default": "",
        "w8": ", weight_bits: 8",
        "s8w8": ", weight_bits: 8, activation_type: int8",
        "island": ", exclude: [/model/backbone/blocks.5/conv/conv.2/conv.2.0/Conv]",
    }
    for name, options in variants.items():
        steps = EXACT + f"  - quantize: {{calibration: {{frames: 4}}{options}}}\n"
        main(
            [str(write_recipe(base / f"{name}.yaml", checkpoint, data, steps)), "--out", str(base)]
        )
        out[name] = base / name
    return out


def _checks(folder: Path) -> dict:
    report = json.loads((folder / "report.json").read_text())
    return next(s for s in report["steps"] if s["name"] == "quantize")["checks"]


def _weight_dqs(model: onnx.ModelProto) -> dict[str, onnx.NodeProto]:
    """Each conv whose weight is a ``DequantizeLinear`` of an int8 initializer, by node name,
    with that DQ: read here from the graph, not by the package's ``int8_convs``."""
    int8 = {i.name for i in model.graph.initializer if i.data_type == onnx.TensorProto.INT8}
    producer = {o: n for n in model.graph.node for o in n.output}
    found = {}
    for node in model.graph.node:
        dq = producer.get(node.input[1]) if node.op_type == "Conv" else None
        if dq is not None and dq.op_type == "DequantizeLinear" and dq.input[0] in int8:
            found[node.name] = dq
    return found


def _arithmetic_rechecked(built: dict[str, Path], name: str) -> dict:
    """The report's ``int8_arithmetic`` once it and the metadata's ``exact_there`` agree with the
    exactness check (proved against plain-loop integer references in test_exactness.py) run here
    on the written file and an eval frame normalised here, not the calibration frame it used."""
    path = built[name] / "model.int8.onnx"
    _, images, _ = load_frames(scan_kamino(built["data"]).split("test")[:1], QUARTER)
    x = np.ascontiguousarray((images.astype(np.float32) / 127.5 - 1.0).transpose(0, 3, 1, 2))
    fresh = check_int8_exactness(path, {"image": x}, threads=1)
    arithmetic = _checks(built[name])["int8_arithmetic"]
    metadata = read_metadata(path)
    assert metadata is not None and metadata.int8 is not None
    assert fresh["exact"] == arithmetic["exact"] == metadata.int8.exact_there, (fresh, arithmetic)
    assert fresh["convs"] == arithmetic["convs"] == len(_weight_dqs(onnx.load(str(path))))
    return arithmetic


def test_default_int8_computes_its_qdq_graph_on_this_cpu(built: dict[str, Path]) -> None:
    """Fails with 8-bit weights on an AVX2 CPU (measured on an AMD EPYC: 35 of 54 convs off by
    up to 113 steps at full size), passes with the 7-bit default on any x86-64 CPU."""
    arithmetic = _arithmetic_rechecked(built, "default")
    assert arithmetic["weight_bits"] == 7 and arithmetic["convs"] > 30
    assert arithmetic["exact"], arithmetic["off_convs"]
    assert arithmetic["worst_lsb"] <= 1
    metadata = read_metadata(built["default"] / "model.int8.onnx")
    assert metadata is not None and metadata.int8 is not None
    assert metadata.int8.exact_on == "any" and metadata.int8.exact_there is True
    assert metadata.int8.built_on.isa_class == cpu_isa()["class"]
    # the stored weights are on the 7-bit grid: no |w| above 64
    model = onnx.load(str(built["default"] / "model.int8.onnx"))
    assert max(int(abs(c.weight).max()) for c in int8_convs(model)) <= 64


def test_8bit_weights_are_exact_only_with_vnni(built: dict[str, Path]) -> None:
    arithmetic = _checks(built["w8"])["int8_arithmetic"]
    metadata = read_metadata(built["w8"] / "model.int8.onnx")
    assert metadata is not None and metadata.int8 is not None
    assert metadata.int8.exact_on == "vnni" and metadata.int8.weight_bits == 8
    isa = cpu_isa()["class"]
    if isa in ("vnni", "amx"):
        assert _arithmetic_rechecked(built, "w8")["exact"], arithmetic["off_convs"]
    elif isa in ("avx2", "avx512"):
        # the saturation the check exists for: large steps, not a rounding tie
        assert not arithmetic["exact"] and arithmetic["worst_lsb"] > 4
    else:
        pytest.skip(f"no x86 int8 kernels to check on this CPU ({isa})")


def test_exactness_check_reads_the_graph_it_runs(built: dict[str, Path]) -> None:
    """Every int8 conv's stored weight, read here from the initializers, is the float graph's
    weight rounded to the nearest step of its DQ scale on the 7-bit grid; the check reads those
    very integers and scales, and the quantizer's ``WeightGrid`` (the grid bias correction, SQNR
    and QAT assume) stores the same integers onnxruntime wrote."""
    int8 = onnx.load(str(built["default"] / "model.int8.onnx"))
    fp32 = onnx.load(str(built["default"] / "model.onnx")).graph.initializer
    floats = {i.name: onnx.numpy_helper.to_array(i).astype(np.float64) for i in fp32}
    inits = {i.name: onnx.numpy_helper.to_array(i) for i in int8.graph.initializer}
    read = {c.node: c for c in int8_convs(int8)}
    dqs = _weight_dqs(int8)
    assert len(dqs) > 30 and set(dqs) == set(read)
    others = [n for n in int8.graph.node if n.op_type == "Conv" and n.name not in dqs]
    assert len(others) <= 2 and all(inits[n.input[1]].dtype == np.float32 for n in others)
    for node, dq in dqs.items():
        w_q, scale = inits[dq.input[0]], inits[dq.input[1]].astype(np.float64)
        assert len(dq.input) < 3 or not inits[dq.input[2]].any(), node  # symmetric
        w = floats[dq.input[0].removesuffix("_quantized")]  # every int8 conv's is found
        step = scale.reshape(-1, *[1] * (w.ndim - 1))
        assert int(np.abs(w_q).max()) <= 64, node
        # half a step, plus the 1e-6 step measured on ties onnxruntime divides in float32
        assert (np.abs(w_q * step - w) <= step * (0.5 + 1e-5)).all(), node
        assert np.array_equal(read[node].weight, w_q) and np.allclose(read[node].w_scale, scale)
        assert np.array_equal(WeightGrid(7).quantize(w.astype(np.float32))[0], w_q), node


def test_int8_activations_with_8bit_weights_are_exact_anywhere(
    built: dict[str, Path], monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Only uint8×int8 pairs are summed in 16 bits: int8 activations (TensorRT's form) with 8-bit
    weights compute their QDQ graph on this CPU, the metadata says any CPU will, and no warning."""
    from cmsnet_export import runtimes

    arithmetic = _arithmetic_rechecked(built, "s8w8")
    assert arithmetic["weight_bits"] == 8 and arithmetic["convs"] > 30
    assert arithmetic["exact"], arithmetic["off_convs"]
    path = built["s8w8"] / "model.int8.onnx"
    metadata = read_metadata(path)
    assert metadata is not None and metadata.int8 is not None
    assert metadata.int8.activation_type == "int8" and metadata.int8.exact_on == "any"
    monkeypatch.setattr(runtimes, "cpu_isa", lambda: {"class": "avx2", "flags": ["avx2"]})
    monkeypatch.setattr(runtimes, "_warned", set())
    with caplog.at_level(logging.WARNING, logger="cmsnet_export.runtimes"):
        runtimes.OrtPredictor(path, threads=1)
    assert not caplog.records


def test_an_artefact_built_for_vnni_warns_once_on_a_cpu_without(
    built: dict[str, Path], monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from cmsnet_export import runtimes

    monkeypatch.setattr(runtimes, "cpu_isa", lambda: {"class": "avx2", "flags": ["avx2"]})
    monkeypatch.setattr(runtimes, "_warned", set())
    path = built["w8"] / "model.int8.onnx"
    with caplog.at_level(logging.WARNING, logger="cmsnet_export.runtimes"):
        runtimes.OrtPredictor(path, threads=1)
        runtimes.OrtPredictor(path, threads=1)
        runtimes.OrtPredictor(built["default"] / "model.int8.onnx", threads=1)
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1, warnings
    assert "model.int8.onnx" in warnings[0] and "no VNNI" in warnings[0]
    assert "weight_bits: 7" in warnings[0]
    monkeypatch.setattr(runtimes, "cpu_isa", lambda: {"class": "vnni", "flags": ["avx512_vnni"]})
    monkeypatch.setattr(runtimes, "_warned", set())
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cmsnet_export.runtimes"):
        runtimes.OrtPredictor(path, threads=1)
    assert not caplog.records


def test_exactness_of_a_graph_without_int8_convs_is_vacuous(built: dict[str, Path]) -> None:
    result = check_int8_exactness(
        built["default"] / "model.onnx", {"image": _frame(built["default"])}, threads=1
    )
    assert result == {
        "convs": 0,
        "exact": True,
        "worst_lsb": 0,
        "worst_node": None,
        "off_convs": [],
    }


def _frame(folder: Path) -> np.ndarray:
    return np.zeros((1, 3, *QUARTER), np.float32)


@pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed (the [openvino] extra)")
@pytest.mark.parametrize("name", ["default", "island"])
def test_onnxruntime_and_openvino_compute_the_same_int8_network(
    built: dict[str, Path], name: str
) -> None:
    """Both runtimes run the 7-bit int8 graph (and its float island) as written, on a trained
    network and real-looking frames: their labels agree (on a random network, one-step rounding
    ties grow block by block into a different labelling, so this is asked of a trained one)."""
    from cmsnet_export.runtimes import OpenVinoPredictor, OrtPredictor

    frames = scan_kamino(built["data"]).frames
    _, images, _ = load_frames(frames, QUARTER)
    artefact = built[name] / "model.int8.onnx"
    ort_labels = OrtPredictor(artefact, threads=1)(images)
    ov_labels = OpenVinoPredictor(artefact, threads=1)(images)
    agreement = float((ort_labels == ov_labels).mean())
    assert len(np.unique(ort_labels)) >= 3  # not one class everywhere
    print(f"{name}: ONNX Runtime vs OpenVINO agree on {100 * agreement:.3f} % of pixels")
    # measured on an AMD EPYC (AVX2): 99.53 % (default), 99.50 % (island) over 12 frames at
    # 121×193, where class boundaries are a larger share of the pixels than at full size
    assert agreement >= 0.99, agreement
