"""Calibration selection, int8 quantization presets, accuracy fallback, CLE, TensorRT cache, FP16.

Everything runs on a CM3 at 65×97 with random weights whose BatchNorm statistics were measured
on random inputs (so activations have sensible ranges), with 3–4 frames: the point is the
mechanics, not the accuracy of an untrained network. Labels of the eval frames are the float
ONNX graph's own predictions, so the float mIoU is 100 % and any int8 disagreement is a drop.
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from conftest import sensitive_cm3
from onnx import numpy_helper
from onnxruntime.quantization import create_calibrator
from onnxruntime.quantization.shape_inference import quant_pre_process
from pydantic import ValidationError

from cmsnet_export.artefact_metadata import (
    ArtefactMetadata,
    InputSpec,
    OutputSpec,
    class_specs,
    read_metadata,
    set_metadata,
)
from cmsnet_export.data.kamino import Frame, KaminoSet, normalise_batch
from cmsnet_export.data.labelme import CLASSES
from cmsnet_export.deploy.conformance import conformance, failure_line
from cmsnet_export.errors import RecipeError
from cmsnet_export.log_setup import print_plain
from cmsnet_export.quantization import (
    FrameReader,
    equalize,
    read_tensorrt_cache,
    select_calibration_frames,
    sensitivity,
    write_tensorrt_cache,
)
from cmsnet_export.quantization.bias_correction import _conv_delta
from cmsnet_export.quantization.calibration import (
    CALIBRATION_METHODS,
    calibrate_in_chunks,
    calibrator_options,
    mse_ranges,
)
from cmsnet_export.quantization.config import CalibrationConfig
from cmsnet_export.quantization.presets import resolve_preset
from cmsnet_export.report.markdown import budget_table
from cmsnet_export.steps import fp16, quantize
from cmsnet_export.steps.base import StepContext
from cmsnet_export.uncertainty import unit_of

SIZE = (65, 97)
CONDITIONS = ("day", "evening", "night", "rain")


def _frame(
    i: int, split: str, condition: str = "day", dusty: bool = False, terrain: str = "unpaved"
):
    rel = f"{terrain}/{condition}/seq{i:03d}_{i:06d}.json"
    return Frame(
        path=Path("/kamino") / rel,
        rel=rel,
        condition=condition,
        terrain=terrain,
        dusty=dusty,
        split=split,
        sequence=f"seq{i:03d}",
    )


def _export(model: torch.nn.Module, output: str, path: Path) -> Path:
    model.output = output
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            torch.zeros(1, 3, *SIZE),
            str(path),
            opset_version=17,
            input_names=["image"],
            output_names=["labels"],
            dynamo=False,
        )
    graph = onnx.load(str(path))  # what the export step writes, so predictors know the input
    set_metadata(
        graph,
        ArtefactMetadata(
            arrangement="CM3",
            classes=class_specs(CLASSES),
            input=InputSpec.of("float_nchw", height=SIZE[0], width=SIZE[1]),
            output=OutputSpec(
                name="labels",
                kind="labels" if output == "argmax" else "logits",
                dtype="int64" if output == "argmax" else "float32",
            ),
        ),
    )
    onnx.save(graph, str(path))
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """FP32 ONNX exports (argmax and logits outputs) of a CM3 with BN-sensible random weights."""
    model = sensitive_cm3(SIZE)
    root = tmp_path_factory.mktemp("models")
    return {
        "argmax": _export(model, "argmax", root / "argmax.onnx"),
        "logits": _export(model, "logits", root / "logits.onnx"),
    }


@pytest.fixture(scope="module")
def dataset(models: dict[str, Path]) -> dict:
    """8 train frames (all conditions, some dusty), 3 val and 3 test frames; labels = float
    predictions."""
    frames = [_frame(i, "train", CONDITIONS[i % 4], dusty=i % 3 == 0) for i in range(8)]
    frames += [_frame(80 + i, "val", CONDITIONS[i % 4]) for i in range(3)]
    frames += [_frame(100 + i, "test", CONDITIONS[i % 4]) for i in range(3)]
    rng = np.random.default_rng(0)
    images = {f.rel: rng.integers(0, 256, (*SIZE, 3), dtype=np.uint8) for f in frames}
    session = ort.InferenceSession(str(models["argmax"]), providers=["CPUExecutionProvider"])
    labels = {
        rel: session.run(None, {"image": normalise_batch(im[None])})[0][0].astype(np.uint8)
        for rel, im in images.items()
    }
    return {"frames": frames, "images": images, "labels": labels}


def _ctx(tmp_path: Path, dataset: dict, onnx_path: Path | None) -> StepContext:
    def load(frames):
        frames = list(frames)
        return (
            frames,
            np.stack([dataset["images"][f.rel] for f in frames]),
            np.stack([dataset["labels"][f.rel] for f in frames]),
        )

    model_path = None
    if onnx_path is not None:
        model_path = tmp_path / "model.onnx"
        shutil.copy(onnx_path, model_path)
    frames = dataset["frames"]
    return StepContext(
        model=None,  # type: ignore[arg-type]  # ONNX-level steps do not touch the torch model
        reference=None,  # type: ignore[arg-type]
        class_names=[f"class{i}" for i in range(10)],
        input_size=SIZE,
        workdir=tmp_path,
        data=KaminoSet(root=Path("/kamino"), frames=frames),
        eval_frames=[f for f in frames if f.split == "test"],
        load=load,
        log=lambda _msg: None,
        onnx_path=model_path,
        float_onnx_path=model_path,
    )


def _quantize(tmp_path: Path, dataset: dict, onnx_path: Path, **config) -> tuple:
    ctx = _ctx(tmp_path, dataset, onnx_path)
    cfg = quantize.QuantizeConfig.model_validate({"calibration": {"frames": 4}, **config})
    return ctx, quantize.apply(cfg, ctx)


# ------------------------------------------------------------------ calibration selection


def test_calibration_selection_is_stratified_seeded_and_disjoint() -> None:
    # 24 day frames, 2 each of evening/night/rain, 4 dusty; half paved (no "unpaved" tag)
    train = [
        _frame(i, "train", "day", dusty=i < 4, terrain="paved" if i % 2 else "unpaved")
        for i in range(24)
    ]
    train += [_frame(50 + i, "train", c) for i, c in enumerate(["evening", "night", "rain"] * 2)]
    evals = [_frame(200 + i, "test", c) for i, c in enumerate(CONDITIONS)]
    config = CalibrationConfig(frames=12, seed=3)
    chosen = select_calibration_frames(train + evals, evals, config)

    assert len(chosen) == 12
    assert len({f.rel for f in chosen}) == 12  # no duplicates
    assert all(f.split == "train" for f in chosen)
    assert not {f.rel for f in chosen} & {f.rel for f in evals}
    counts = {t: sum(t in f.tags for f in chosen) for t in ("evening", "night", "rain", "dusty")}
    # 12 frames over 6 present tags: 2 rounds, every rare tag got its 2 frames (all it has)
    assert counts == {"evening": 2, "night": 2, "rain": 2, "dusty": 2}
    # seeded and deterministic
    assert [f.rel for f in select_calibration_frames(train, evals, config)] == [
        f.rel for f in chosen
    ]
    other = select_calibration_frames(train, evals, CalibrationConfig(frames=12, seed=4))
    assert [f.rel for f in other] != [f.rel for f in chosen]
    # unstratified draws are a plain seeded shuffle: the rare conditions are not guaranteed
    plain = select_calibration_frames(train, evals, CalibrationConfig(frames=12, stratify="none"))
    assert len(plain) == 12 and len({f.rel for f in plain}) == 12
    # fewer candidates than requested: all of them, once
    everything = select_calibration_frames(train, evals, CalibrationConfig(frames=500))
    assert sorted(f.rel for f in everything) == sorted(f.rel for f in train)


def test_calibration_selection_errors() -> None:
    train = [_frame(i, "train") for i in range(4)]
    evals = [_frame(100, "test")]
    with pytest.raises(RecipeError, match="no frames to calibrate on"):
        select_calibration_frames(train + evals, evals, CalibrationConfig(split="val"))
    with pytest.raises(RecipeError, match="the split the accuracy is measured on"):
        select_calibration_frames(train + evals, evals, CalibrationConfig(split="test"))
    # the same file listed under train and used as an eval frame: leakage
    leaked = Frame(**{**evals[0].__dict__, "split": "train"})
    with pytest.raises(RecipeError, match="also eval frames"):
        select_calibration_frames([*train, leaked], evals, CalibrationConfig())


def test_config_and_order_errors(tmp_path: Path, dataset: dict) -> None:
    with pytest.raises(ValidationError):
        quantize.QuantizeConfig.model_validate({"calibration": {"method": "kl-divergence"}})
    with pytest.raises(ValidationError):
        quantize.QuantizeConfig.model_validate({"calibration": {"frames": 0}})
    with pytest.raises(ValidationError, match=r"needs activation_type int8"):
        quantize.QuantizeConfig.model_validate({"target": "tensorrt", "activation_type": "uint8"})
    with pytest.raises(ValidationError):
        quantize.QuantizeConfig.model_validate({"tensorrt_version": "eight"})
    ctx = _ctx(tmp_path, dataset, None)
    with pytest.raises(RecipeError, match="quantize must come after export"):
        quantize.apply(quantize.QuantizeConfig(), ctx)
    with pytest.raises(RecipeError, match="opset"):
        resolve_preset(quantize.QuantizeConfig(target="tensorrt"), opset=12)


# ------------------------------------------------------------------ presets


def test_onnxruntime_preset_shrinks_the_file(tmp_path: Path, dataset: dict, models) -> None:
    ctx, result = _quantize(tmp_path, dataset, models["argmax"])
    assert ctx.onnx_path == tmp_path / "model.int8.onnx"
    assert ctx.precision == "int8"
    checks = result.checks
    assert checks["bytes_int8"] <= 0.35 * checks["bytes_float"]
    assert len(checks["calibration"]["frames"]) == 4
    assert checks["calibration"]["method"] == "minmax"
    assert {"day", "evening", "night", "rain"} <= set(checks["calibration"]["tags"])
    worst = checks["worst_tensors_sqnr"]
    assert len(worst) == 10 and all(isinstance(w["sqnr_db"], float) for w in worst)
    assert [w["sqnr_db"] for w in worst] == sorted(w["sqnr_db"] for w in worst)
    assert (
        checks["qdq"]["weights"]["count"] > 0 and checks["qdq"]["weights"]["zero_points_all_zero"]
    )
    # weights are stored as int8 initializers
    graph = onnx.load(str(ctx.onnx_path))
    assert any(i.data_type == onnx.TensorProto.INT8 for i in graph.graph.initializer)
    labels = ort.InferenceSession(str(ctx.onnx_path)).run(
        None, {"image": normalise_batch(dataset["images"][dataset["frames"][0].rel][None])}
    )[0]
    assert labels.shape == (1, *SIZE)
    assert ctx.notes and "onnxruntime preset" in ctx.notes[0]
    # the preset keeps the RGB stem in float (faster in onnxruntime here), and says so
    stem = [e for e in checks["excluded"] if e["reason"].startswith("float_stem")]
    assert [e["node"] for e in stem] == ["/backbone/stem/stem.0/Conv"]
    producers = {o: n for n in graph.graph.node for o in n.output}
    stem_node = next(n for n in graph.graph.node if n.name == stem[0]["node"])
    assert stem_node.op_type == "Conv" and stem_node.input[1] in {
        i.name for i in graph.graph.initializer if i.data_type == onnx.TensorProto.FLOAT
    }
    assert producers.get(stem_node.input[0]) is None  # reads the float image directly


def _head_chain(graph: onnx.ModelProto) -> list[str]:
    """Op types from the last Conv to the labels, along each node's data input."""
    producers = {o: n for n in graph.graph.node for o in n.output}
    chain, node = [], producers[graph.graph.output[0].name]
    while chain[-1:] != ["Conv"]:
        chain.append(node.op_type)
        node = producers.get(node.input[0])
    return chain[::-1]


def test_the_head_stays_in_float_where_the_preset_says(
    tmp_path: Path, dataset: dict, models
) -> None:
    """8-bit logits tie at class boundaries: the classifier, its upsample and the ArgMax stay
    float for every preset (recorded with the reason; TensorRT runs them in FP16), int8 when
    asked."""
    chain = ["Conv", "Resize", "ArgMax"]
    for target, float_head, expected, listed in (
        ("onnxruntime", None, chain, chain),
        ("openvino", None, chain, chain),
        ("tensorrt", None, chain, ["Conv"]),  # it never quantizes a Resize or an ArgMax
        ("onnxruntime", False, None, None),
        ("tensorrt", False, None, None),
    ):
        folder = tmp_path / f"{target}-{float_head}"
        folder.mkdir()
        ctx, result = _quantize(
            folder, dataset, models["argmax"], target=target, float_head=float_head
        )
        graph = onnx.load(str(ctx.onnx_path))
        head = [e for e in result.checks["excluded"] if e["reason"].startswith("float_head")]
        if expected is None:  # the head quantized: at its logits, or (tensorrt) at its input
            assert head == [], target
            producers = {o: n for n in graph.graph.node for o in n.output}
            classifier = producers[graph.graph.output[0].name]
            while classifier.op_type != "Conv":
                classifier = producers[classifier.input[0]]
            reads_dq = producers[classifier.input[0]].op_type == "DequantizeLinear"
            assert "QuantizeLinear" in _head_chain(graph) or reads_dq, target
            continue
        assert [e["op"] for e in head] == listed[::-1]
        assert all(e["reason"] == f"float_head ({target} preset)" for e in head)
        assert _head_chain(graph) == expected  # no Q/DQ from the classifier to the labels
        classifier = next(n for n in graph.graph.node if n.name == head[-1]["node"])
        float_weights = {
            i.name for i in graph.graph.initializer if i.data_type == onnx.TensorProto.FLOAT
        }
        assert classifier.input[1] in float_weights


def _ort_graph(path: Path, tmp_path: Path) -> onnx.ModelProto:
    """The graph ONNX Runtime executes, up to its hardware-specific layout rewrites."""
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    options.optimized_model_filepath = str(tmp_path / "ort_view.onnx")
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return onnx.load(options.optimized_model_filepath)


def test_nodes_kept_in_float_run_in_float_in_onnxruntime(
    tmp_path: Path, dataset: dict, models
) -> None:
    kept = [
        "/backbone/blocks.5/conv/conv.2/conv.2.0/Conv",  # its input's DQ feeds only it
        "/backbone/blocks.5/conv/conv.0/conv.0.0/Conv",  # its input's DQ also feeds the residual Add
    ]
    ctx, _ = _quantize(tmp_path, dataset, models["logits"], exclude=kept)
    # left alone, onnxruntime would quantize these nodes' float weights per tensor and fuse them
    # into QLinearConvs: the excluded nodes must reach the executed graph as float Convs
    executed = _ort_graph(ctx.onnx_path, tmp_path)
    float_convs = sorted(n.name for n in executed.graph.node if n.op_type == "Conv")
    assert float_convs == sorted(["/backbone/stem/stem.0/Conv", "/classifier/Conv", *kept])
    assert any(n.op_type == "QLinearAdd" for n in executed.graph.node)  # neighbours stay int8
    quantized = [n for n in executed.graph.node if n.op_type == "QLinearConv"]
    assert len(quantized) == sum(
        n.op_type == "Conv" for n in onnx.load(str(models["logits"])).graph.node
    ) - len(float_convs)


def test_tensorrt_preset_symmetric_and_calibration_cache(
    tmp_path: Path, dataset: dict, models
) -> None:
    ctx, result = _quantize(
        tmp_path,
        dataset,
        models["argmax"],
        target="tensorrt",
        tensorrt_calibration_cache=True,
        calibration={"frames": 4, "method": "percentile", "percentile": 99.99},
    )
    assert result.checks["calibration"]["method"] == "percentile"
    assert not any(e["reason"].startswith("float_stem") for e in result.checks["excluded"])
    graph = onnx.load(str(ctx.onnx_path))
    inits = {i.name: numpy_helper.to_array(i) for i in graph.graph.initializer}
    qdq = [n for n in graph.graph.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    zero_points = [inits[n.input[2]] for n in qdq if len(n.input) > 2]
    assert zero_points and all((z == 0).all() for z in zero_points)
    assert all(result.checks["qdq"][k]["zero_points_all_zero"] for k in ("activations", "weights"))
    # weights kept in float behind their own Q→DQ pair; every residual Add input dequantized
    assert any(n.op_type == "QuantizeLinear" and n.input[0] in inits for n in qdq)
    assert not any(v.dtype == np.int8 and v.ndim == 4 for v in inits.values())
    producers = {o: n for n in graph.graph.node for o in n.output}
    adds = [n for n in graph.graph.node if n.op_type == "Add"]
    assert adds and all(producers[i].op_type == "DequantizeLinear" for n in adds for i in n.input)
    assert any("weights kept in float with Q/DQ pairs" in note for note in ctx.notes)
    assert any("trtexec --onnx=model.int8.onnx --int8 --fp16" in note for note in ctx.notes)
    assert any("trtexec --onnx=model.onnx --int8 --calib=calibration.cache" in n for n in ctx.notes)

    cache = ctx.extra_files["calibration.cache"]
    assert cache.read_text().splitlines()[0] == "TRT-8601-EntropyCalibration2"
    parsed = read_tensorrt_cache(cache)
    used = {
        name: float(value)
        for name, value in (
            line.rsplit(": ", 1)
            for line in ctx.extra_files["dynamic_range.txt"].read_text().splitlines()
        )
    }
    assert parsed.keys() == used.keys() and len(used) > 50
    for name, amax in used.items():
        assert parsed[name] == pytest.approx(amax, rel=1e-6)  # float32 round trip of amax/127
    # the input's range: the 99.99th percentile of |x| over the calibration frames, computed
    # here (onnxruntime's histogram puts it within a bin, 1/2048 of the range, of the exact one)
    calibration = result.checks["calibration"]["frames"]
    x = normalise_batch(np.stack([dataset["images"][rel] for rel in calibration]))
    assert parsed["image"] == pytest.approx(float(np.percentile(np.abs(x), 99.99)), abs=1 / 2048)
    clipped = [v for k, v in parsed.items() if k.endswith("Clip_output_0")]
    assert clipped and max(clipped) <= 6.0 + 1e-5  # ReLU6 outputs never exceed 6


def test_tensorrt_preset_places_qdq_as_nvidia_recommends(
    tmp_path: Path, dataset: dict, models
) -> None:
    """Q/DQ at the inputs of every conv but the head's and of both inputs of each residual Add,
    none at a conv's output: no ReLU6 reads a dequantized tensor (the old placement quantized
    each conv's pre-activation, which TensorRT fuses away), weights per output channel on axis
    0, every zero point 0; the report lists the precision the engine runs each layer in."""
    ctx, result = _quantize(tmp_path, dataset, models["argmax"], target="tensorrt")
    graph = onnx.load(str(ctx.onnx_path))
    inits = {i.name: numpy_helper.to_array(i) for i in graph.graph.initializer}
    producers = {o: n for n in graph.graph.node for o in n.output}

    def read_through_dq(node: onnx.NodeProto, i: int) -> bool:
        writer = producers.get(node.input[i])
        return writer is not None and writer.op_type == "DequantizeLinear"

    convs = [n for n in graph.graph.node if n.op_type == "Conv"]
    float_convs = [c.name for c in convs if not read_through_dq(c, 0)]
    assert float_convs == ["/classifier/Conv"]
    assert all(read_through_dq(c, 1) for c in convs if c.name not in float_convs)
    activations = [n for n in graph.graph.node if n.op_type in ("Clip", "Relu")]
    assert activations and not any(read_through_dq(a, 0) for a in activations)
    adds = [n for n in graph.graph.node if n.op_type == "Add"]
    assert adds and all(read_through_dq(a, i) for a in adds for i in (0, 1))
    # a tensor is quantized only for a conv or an Add; its other readers (the global pooling)
    # read the same int8 values, stored once
    quantized_for: dict[str, set[str]] = {}
    for dq in (n for n in graph.graph.node if n.op_type == "DequantizeLinear"):
        source = producers[dq.input[0]].input[0] if dq.input[0] in producers else dq.input[0]
        readers = {c.op_type for c in graph.graph.node if dq.output[0] in c.input}
        quantized_for.setdefault(source, set()).update(readers)
    assert all(readers & {"Conv", "Add"} for readers in quantized_for.values())
    for node in graph.graph.node:
        if node.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            continue
        assert (inits[node.input[2]] == 0).all() and inits[node.input[2]].dtype == np.int8
        scale = inits[node.input[1]]
        if scale.size > 1:  # per channel: a conv weight's output channels
            axis = next(a.i for a in node.attribute if a.name == "axis")
            source = node.input[0] if node.input[0] in inits else producers[node.input[0]].input[0]
            assert axis == 0 and inits[source].shape[0] == scale.size
    report = result.checks["tensorrt_precisions"]
    assert report["float_layers"] == ["/classifier/Conv"] and report["build"] == "--int8 --fp16"
    assert report["layers"]["/classifier/Conv"] == "fp16"
    resize = next(n for n in graph.graph.node if n.op_type == "Resize")
    assert report["tensors"][resize.output[0]] == "fp16"
    # an activation only Q nodes read is stored int8 (the Q fuses into the conv writing it);
    # one a float layer reads (the head's input) stays in the build's float precision
    readers: dict[str, set[str]] = {}
    for node in graph.graph.node:
        for name in node.input:
            readers.setdefault(name, set()).add(node.op_type)
    expected = {
        a.output[0]: "int8" if readers.get(a.output[0]) == {"QuantizeLinear"} else "fp16"
        for a in activations
    }
    assert {t: report["tensors"][t] for t in expected} == expected
    assert set(expected.values()) == {"int8", "fp16"}


def test_tensorrt_nodes_kept_in_float_leave_a_graph_tensorrt_imports(
    tmp_path: Path, dataset: dict, models
) -> None:
    """What the budget's fallback does (nodes kept in float, Q/DQ removed from their inputs)
    leaves a graph both TensorRT generations import, with those convs in FP16 in the report."""
    kept = [
        "/backbone/blocks.5/conv/conv.0/conv.0.0/Conv",
        "/backbone/blocks.5/conv/conv.2/conv.2.0/Conv",
    ]
    ctx, result = _quantize(tmp_path, dataset, models["argmax"], target="tensorrt", exclude=kept)
    for target in ("tensorrt-8.6", "tensorrt-10"):
        verdict = conformance(ctx.onnx_path, target)
        assert verdict["passed"], failure_line(verdict)
    layers = result.checks["tensorrt_precisions"]["layers"]
    assert {n for n, p in layers.items() if p == "fp16"} == {*kept, "/classifier/Conv"}
    graph = onnx.load(str(ctx.onnx_path))
    producers = {o: n for n in graph.graph.node for o in n.output}
    for node in (n for n in graph.graph.node if n.name in kept):  # float weights, no Q/DQ
        assert node.input[1] not in producers and node.input[1] in {
            i.name for i in graph.graph.initializer
        }


def test_tensorrt_adaround_rounding_is_stored_where_tensorrt_reads_it(
    tmp_path: Path, dataset: dict, models
) -> None:
    """TensorRT quantizes the float weights behind each Q/DQ itself: AdaRound's choice survives
    only if each written weight lies on its own Q's grid (w = scale · q), and some weights then
    round otherwise than their float originals would."""
    adaround = {"iterations": 20, "frames": 4, "crop": None, "positions": 256}
    ctx, _ = _quantize(tmp_path, dataset, models["argmax"], target="tensorrt", adaround=adaround)
    graph = onnx.load(str(ctx.onnx_path))
    inits = {i.name: numpy_helper.to_array(i) for i in graph.graph.initializer}
    original = {
        i.name: numpy_helper.to_array(i) for i in onnx.load(str(models["argmax"])).graph.initializer
    }
    moved = checked = 0
    for q in graph.graph.node:
        if q.op_type != "QuantizeLinear" or q.input[0] not in inits:
            continue
        w, scale = inits[q.input[0]], inits[q.input[1]]
        step = scale.reshape(-1, *[1] * (w.ndim - 1)) if scale.size > 1 else scale
        on_grid = w / step
        assert np.abs(on_grid - np.round(on_grid)).max() < 1e-3, q.input[0]
        if q.input[0] in original:
            moved += int((np.round(original[q.input[0]] / step) != np.round(on_grid)).sum())
        checked += 1
    assert checked > 40 and moved > 0


def test_calibration_in_chunks_sees_every_frame(tmp_path: Path, dataset: dict, models) -> None:
    # frames are fed a couple at a time (bounded memory); the ranges must still cover all of them
    images = np.stack([dataset["images"][f.rel] for f in dataset["frames"][:5]])
    reader = FrameReader(str(models["logits"]), images)

    def ranges(method: str, chunked: bool) -> dict[str, tuple[float, float]]:
        calibrator = create_calibrator(
            models["logits"],
            [],
            augmented_model_path=str(tmp_path / f"{method}{chunked}.onnx"),
            calibrate_method=CALIBRATION_METHODS[method],
            extra_options=calibrator_options(CalibrationConfig(method=method)),
        )
        if chunked:
            data = calibrate_in_chunks(calibrator, reader)
        else:
            calibrator.collect_data(reader)
            reader.rewind()
            data = calibrator.compute_data()
        return {
            k: tuple(float(np.asarray(v).reshape(-1)[0]) for v in t.range_value)
            for k, t in data.data.items()
        }

    assert ranges("minmax", True) == ranges("minmax", False)  # exact: min/max merge
    whole, chunked = ranges("percentile", False), ranges("percentile", True)
    assert whole.keys() == chunked.keys() and len(whole) > 50
    for name, (lo, hi) in whole.items():  # histograms merged across chunks: re-binned, close
        width = hi - lo
        assert chunked[name][0] == pytest.approx(lo, abs=0.05 * width), name
        assert chunked[name][1] == pytest.approx(hi, abs=0.05 * width), name


def test_sqnr_in_groups_equals_all_at_once(
    tmp_path: Path, dataset: dict, models, monkeypatch
) -> None:
    ctx, _ = _quantize(tmp_path, dataset, models["logits"])
    images = np.stack([dataset["images"][f.rel] for f in dataset["frames"][:2]])
    reader = FrameReader(str(models["logits"]), images)

    def sqnr(groups: int) -> dict:
        monkeypatch.setattr(sensitivity, "SQNR_GROUPS", groups)
        work = tmp_path / f"sqnr{groups}"
        work.mkdir()
        result = sensitivity.activation_sqnr(models["logits"], ctx.onnx_path, reader, work, 2)
        assert not list(work.iterdir())  # its augmented graphs are removed
        return result

    whole = sqnr(1)
    assert len(whole) > 50 and all("xmodel_sqnr_db" in v for v in whole.values())
    grouped = sqnr(3)
    assert grouped.keys() == whole.keys()
    for name, values in whole.items():
        assert grouped[name] == pytest.approx(values), name


def test_tensorrt_cache_format(tmp_path: Path) -> None:
    path = write_tensorrt_cache(
        {"input:0": 1.0, "x": 127.0 / 128.0}, tmp_path / "c.cache", "10.14.1"
    )
    lines = path.read_text().splitlines()
    assert lines[0] == "TRT-101401-EntropyCalibration2"
    assert "input:0: 3c010204" in lines  # float32 bits of 1/127, big-endian hex
    assert read_tensorrt_cache(path) == pytest.approx({"input:0": 1.0, "x": 127 / 128})


# ------------------------------------------------------------------ accuracy budget


def test_accuracy_fallback_fails_with_the_numbers(tmp_path: Path, dataset: dict, models) -> None:
    with pytest.raises(RecipeError) as info:
        _quantize(
            tmp_path, dataset, models["argmax"], accuracy={"max_miou_drop": 0.0, "max_excluded": 3}
        )
    message = str(info.value)
    assert "mIoU drop " in message and "> 0.0 pp" in message
    assert "keeping 3 node(s) in float" in message and "max_excluded 3" in message


def test_accuracy_fallback_excludes_nodes_until_the_budget_holds(
    tmp_path: Path, dataset: dict, models
) -> None:
    # backbone in float (user exclusion), the head quantized: a drop that exclusions can fix
    _, result = _quantize(
        tmp_path,
        dataset,
        models["argmax"],
        exclude=["/backbone/*"],
        float_head=False,
        accuracy={"max_miou_drop": 0.0, "max_excluded": 20, "method": "sqnr"},
    )
    accuracy = result.checks["accuracy"]
    fitted, reported = accuracy["fitted"], accuracy["reported"]
    assert fitted["rounds"][0]["miou_drop_pp"] > 0.0  # quantizing the head did cost labels
    assert fitted["miou_drop_pp"] <= 0.0 and fitted["holds"] is True
    assert accuracy["reference"] == "float ONNX"
    # fitted on the val frames, reported on the test frames, never the same frame
    val = [f.rel for f in dataset["frames"] if f.split == "val"]
    test = [f.rel for f in dataset["frames"] if f.split == "test"]
    assert (fitted["split"], fitted["frames"]) == ("val", val)
    assert (reported["split"], reported["frames"]) == ("test", test)
    assert reported["holds"] is (not reported["missed"])
    assert reported["holds"] is (reported["miou_drop_pp"] <= 0.0)
    excluded = result.checks["excluded"]
    assert excluded[0]["pattern"] == "/backbone/*" and len(excluded[0]["nodes"]) > 50
    auto = excluded[1:]
    assert auto and all(isinstance(e["sqnr_db"], float) and e["reason"] for e in auto)
    assert all(not e["node"].startswith("/backbone/") for e in auto)
    assert len(fitted["rounds"]) >= 2
    assert f"{len(auto) + len(excluded[0]['nodes'])} node(s) kept in float" in result.summary


#: Each knob alone, made to bind: how to tell from a fallback round that it is missed.
KNOBS = {
    "max_miou_drop": ({"max_miou_drop": 0.0}, lambda r: r["miou_drop_pp"] > 0.0),
    "max_condition_drop": (
        {"max_miou_drop": 100.0, "max_condition_drop": 0.0},
        lambda r: r["worst_condition_drop_pp"] > 0.0,
    ),
    "min_pixel_agreement": (
        {"max_miou_drop": 100.0, "min_pixel_agreement": 0.9999},
        lambda r: r["pixel_agreement"] < 0.9999,
    ),
    "min_condition_agreement": (
        {"max_miou_drop": 100.0, "min_condition_agreement": 0.9999},
        lambda r: r["lowest_condition_agreement"] < 0.9999,
    ),
    "drop_one": ({"max_miou_drop": 0.0, "method": "drop_one"}, lambda r: r["miou_drop_pp"] > 0.0),
    "frames": ({"max_miou_drop": 0.0, "frames": 2}, lambda r: r["miou_drop_pp"] > 0.0),
}


@pytest.mark.parametrize("knob", list(KNOBS))
def test_each_budget_knob_binds_and_the_fallback_keeps_nodes_until_it_holds(
    knob: str, tmp_path: Path, dataset: dict, models
) -> None:
    budget, missed = KNOBS[knob]
    ctx, result = _quantize(
        tmp_path,
        dataset,
        models["argmax"],
        exclude=["/backbone/*"],
        accuracy={**budget, "max_excluded": 20, "batch": 1},
    )
    fitted = result.checks["accuracy"]["fitted"]
    rounds = fitted["rounds"]
    # missed fully int8 and in every round but the last: nodes were kept only until it held
    assert all(missed(r) for r in rounds[:-1]) and not missed(rounds[-1]), rounds
    assert len(rounds) >= 2 and fitted["holds"] is True
    auto = [e for e in result.checks["excluded"] if e["reason"].startswith("accuracy budget")]
    assert len(auto) == rounds[-1]["excluded"]
    val = [f.rel for f in dataset["frames"] if f.split == "val"]
    if knob == "drop_one":
        assert all("drop-one gain" in e["reason"] and "drop_pp_alone" in e for e in auto)
        gains = [e["drop_pp_alone"] for e in auto]
        assert gains == sorted(gains)  # the measured best first
    if knob == "min_condition_agreement":  # report.md/html name the condition that bound
        # each condition's agreement from per-frame pixel counts, computed here in ONNX Runtime
        # (the int8 graph against the float graph on the val frames): of the written graph, as
        # fitted says (every condition at 1 there, so the one named is one of the lowest); and
        # of the graph fully int8 (quantized again without the budget: the graph of round 0),
        # whose single lowest condition round 0 names
        final = _agreement_by_tag(ctx.onnx_path, models["argmax"], dataset)
        assert fitted["per_condition_agreement"] == pytest.approx(final, abs=1e-6)
        named = rounds[-1]["lowest_agreement_condition"]
        assert final[named] == pytest.approx(min(final.values()), abs=1e-6)
        (tmp_path / "fully").mkdir()
        fully, _ = _quantize(tmp_path / "fully", dataset, models["argmax"], exclude=["/backbone/*"])
        first = _agreement_by_tag(fully.onnx_path, models["argmax"], dataset)
        low, second = sorted(first.values())[:2]
        assert low < second  # one lowest condition, no tie
        lowest = next(tag for tag, value in first.items() if value == low)
        assert (rounds[0]["excluded"], rounds[0]["lowest_agreement_condition"]) == (0, lowest)
        assert rounds[0]["lowest_condition_agreement"] == pytest.approx(low, abs=1e-6)
        row = budget_table({"steps": [{"checks": result.checks}]})[1][0]
        assert row[-2].startswith(f"{named} ") and row[-1] == "yes"
    if knob == "frames":
        assert fitted["frames"] == [val[0], val[-1]]  # 2 frames spread over the split
    else:
        assert fitted["frames"] == val


def _agreement_by_tag(int8_path: Path, float_path: Path, dataset: dict) -> dict[str, float]:
    """Each val tag's share of pixels the int8 graph labels as the float graph does, from
    per-frame counts of their labels in ONNX Runtime."""
    same: dict[str, int] = {}
    pixels: dict[str, int] = {}
    int8 = ort.InferenceSession(str(int8_path), providers=["CPUExecutionProvider"])
    fp32 = ort.InferenceSession(str(float_path), providers=["CPUExecutionProvider"])
    for frame in (f for f in dataset["frames"] if f.split == "val"):
        x = normalise_batch(dataset["images"][frame.rel][None])
        equal = int((int8.run(None, {"image": x})[0] == fp32.run(None, {"image": x})[0]).sum())
        for tag in frame.tags:
            same[tag] = same.get(tag, 0) + equal
            pixels[tag] = pixels.get(tag, 0) + SIZE[0] * SIZE[1]
    return {tag: same[tag] / pixels[tag] for tag in same}


def test_budget_refuses_to_fit_on_the_eval_split(tmp_path: Path, dataset: dict, models) -> None:
    with pytest.raises(RecipeError, match=r"accuracy\.split is 'test', the eval split"):
        _quantize(
            tmp_path, dataset, models["argmax"], accuracy={"max_miou_drop": 1, "split": "test"}
        )
    with pytest.raises(RecipeError, match="split 'nope' has no frames to fit"):
        _quantize(
            tmp_path, dataset, models["argmax"], accuracy={"max_miou_drop": 1, "split": "nope"}
        )
    # calibration may not draw on the frames the budget is fitted on either
    with pytest.raises(RecipeError, match=r"calibration\.split is 'val', the split the accuracy"):
        _quantize(
            tmp_path,
            dataset,
            models["argmax"],
            calibration={"frames": 4, "split": "val"},
            accuracy={"max_miou_drop": 1},
        )


# ------------------------------------------------------------------ CLE, bias correction, FP16


def test_cle_leaves_float_outputs_unchanged(tmp_path: Path, dataset: dict, models) -> None:
    pre = tmp_path / "pre.onnx"
    quant_pre_process(str(models["logits"]), str(pre))
    equalized, report = equalize(onnx.load(str(pre)))
    onnx.checker.check_model(equalized)
    stats = report.to_dict()
    assert stats["pairs"] >= 30 and stats["clips_rewritten_as_relu_min"] > 0
    assert stats["range_ratio_after_median"] < stats["range_ratio_before_median"] / 3
    out = tmp_path / "cle.onnx"
    onnx.save(equalized, str(out))
    x = normalise_batch(np.stack([dataset["images"][f.rel] for f in dataset["frames"][:2]]))
    before = ort.InferenceSession(str(pre)).run(None, {"image": x[:1]})[0]
    after = ort.InferenceSession(str(out)).run(None, {"image": x[:1]})[0]
    scale = max(1.0, float(np.abs(before).max()))
    assert np.abs(after - before).max() <= 2e-5 * scale


def test_equalize_and_bias_correction_in_the_step(tmp_path: Path, dataset: dict, models) -> None:
    ctx, result = _quantize(
        tmp_path, dataset, models["argmax"], equalize=True, bias_correction=True, per_channel=False
    )
    assert result.checks["equalization"]["pairs"] >= 30
    corrected = result.checks["bias_correction"]
    assert corrected["convs"] > 30 and corrected["max_abs_shift"] > 0
    assert ctx.onnx_path is not None
    graph = onnx.load(str(ctx.onnx_path))  # an int8 graph of the equalized, corrected model
    assert {"QuantizeLinear", "DequantizeLinear"} <= {n.op_type for n in graph.graph.node}
    x = normalise_batch(dataset["images"][dataset["frames"][0].rel][None])
    assert ort.InferenceSession(str(ctx.onnx_path)).run(None, {"image": x})[0].shape == (1, *SIZE)


def test_fp16_outputs_close_to_fp32(tmp_path: Path, dataset: dict, models) -> None:
    """The FP16 graph itself, run here on the eval frames, against the FP32 one (not the step's
    own figures only): FP16 weights and arithmetic, float32 I/O, logits within 5 %."""
    ctx = _ctx(tmp_path, dataset, models["logits"])
    result = fp16.apply(fp16.Fp16Config(), ctx)
    assert ctx.onnx_path == tmp_path / "model.fp16.onnx" and ctx.precision == "fp16"
    graph = onnx.load(str(ctx.onnx_path))
    assert graph.graph.output[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    convs = {n.input[1] for n in graph.graph.node if n.op_type == "Conv"}
    weights = [i for i in graph.graph.initializer if i.name in convs]
    assert weights and all(w.data_type == onnx.TensorProto.FLOAT16 for w in weights)
    half = ort.InferenceSession(str(ctx.onnx_path), providers=["CPUExecutionProvider"])
    full = ort.InferenceSession(str(models["logits"]), providers=["CPUExecutionProvider"])
    diff, scale, same = 0.0, 0.0, []
    for frame in ctx.eval_frames:
        x = normalise_batch(dataset["images"][frame.rel][None])
        a, b = full.run(None, {"image": x})[0], half.run(None, {"image": x})[0]
        assert b.dtype == np.float32 and np.isfinite(b).all()
        assert not np.array_equal(a, b)  # really another precision, not the FP32 graph
        diff, scale = max(diff, float(np.abs(a - b).max())), max(scale, float(np.abs(a).max()))
        same.append(float((a.argmax(1) == b.argmax(1)).mean()))
    assert diff <= 0.05 * scale and min(same) >= 0.9, (diff, scale, same)
    checks = result.checks
    # the step's own check measured the same thing on its first frames
    assert checks["frames"] == [f.rel for f in ctx.eval_frames[: fp16.CHECK_FRAMES]]
    assert checks["max_abs_diff"] > 0 and checks["label_agreement"] >= min(same[:2])
    assert "onnxruntime" in checks["runtime"] and "CPUExecutionProvider" in checks["runtime"]
    assert any("GPU" in note for note in ctx.notes)
    assert checks["bytes_fp16"] < 0.6 * checks["bytes_fp32"]


@pytest.mark.parametrize(
    ("cin", "cout", "kernel", "stride", "dilation", "pad", "group"),
    [
        (8, 16, 3, 1, 1, 1, 1),
        (12, 12, 3, 2, 1, 1, 12),
        (12, 12, 3, 1, 2, 2, 12),
        (6, 4, 3, 2, 1, 1, 2),
    ],
)
def test_bias_correction_shift_is_the_mean_conv_output(
    cin: int, cout: int, kernel: int, stride: int, dilation: int, pad: int, group: int
) -> None:
    """The tap-mean shortcut equals mean(conv(x, ΔW)) computed by a real convolution."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, cin, 13, 17)).astype(np.float32)
    delta = rng.normal(size=(cout, cin // group, kernel, kernel)).astype(np.float32)
    node = onnx.helper.make_node(
        "Conv",
        ["x", "w"],
        ["y"],
        pads=[pad] * 4,
        strides=[stride] * 2,
        dilations=[dilation] * 2,
        group=group,
    )
    conv = torch.nn.functional.conv2d(
        torch.from_numpy(x),
        torch.from_numpy(delta),
        stride=stride,
        padding=pad,
        dilation=dilation,
        groups=group,
    )
    expected = conv.mean(dim=(0, 2, 3)).numpy()
    assert np.abs(_conv_delta(x, delta, node) - expected).max() < 1e-5


# ------------------------------------------------------------------ the budget's confidence,
# its warnings, and what it reports where fitting and reporting disagree

#: fully int8 but the backbone (quick), and nothing the fallback may keep in float
LEARN = {"exclude": ["/backbone/*"], "accuracy": {"max_miou_drop": 100.0, "max_excluded": 0}}


def _budget(tmp_path: Path, dataset: dict, models, name: str, accuracy: dict) -> tuple:
    """The quantize step with ``accuracy`` (over LEARN's) in its own folder; the context logs
    into a list."""
    folder = tmp_path / name
    folder.mkdir()
    ctx = _ctx(folder, dataset, models["argmax"])
    logged: list[str] = []
    ctx.log = logged.append
    config = quantize.QuantizeConfig.model_validate(
        {**LEARN, "calibration": {"frames": 4}, "accuracy": {**LEARN["accuracy"], **accuracy}}
    )
    return quantize.apply(config, ctx), logged


def test_with_confidence_a_bound_must_hold_at_the_intervals_end(
    tmp_path: Path, dataset: dict, models
) -> None:
    learned, _ = _budget(tmp_path, dataset, models, "learn", {})
    fitted = learned.checks["accuracy"]["fitted"]
    drop, (low, high) = fitted["miou_drop_pp"], fitted["intervals"]["miou_drop_pp"]
    assert low < drop < high  # 3 val frames, 3 sequences: a real spread
    limit = (drop + high) / 2  # above the measured drop, below its 90 % upper end
    point, _ = _budget(tmp_path, dataset, models, "point", {"max_miou_drop": limit})
    assert point.checks["accuracy"]["fitted"]["holds"] is True
    with pytest.raises(RecipeError) as missed:
        _budget(tmp_path, dataset, models, "sure", {"max_miou_drop": limit, "confidence": 0.9})
    assert (
        f"mIoU drop {drop:.3f} pp, upper end of its 90% interval {high:.3f} pp > {limit} pp"
        in str(missed.value)
    )


def test_too_few_sequences_and_a_shared_sequence_warn_in_bold(
    tmp_path: Path, dataset: dict, models, capsys: pytest.CaptureFixture[str]
) -> None:
    result, logged = _budget(tmp_path, dataset, models, "few", {})
    fitted = result.checks["accuracy"]["fitted"]
    few = (
        "The budget was fitted on 3 val frames from only 3 sequence(s) (accuracy.min_sequences 12)"
    )
    assert fitted["warnings"][0].startswith(few)
    assert fitted["warnings"][1] == (
        "The budget was fitted on fewer than 10 val frames (accuracy.min_condition_frames) in: "
        "day 1, evening 1, night 1, unpaved 3."
    )
    assert f"[bold yellow]warning: {fitted['warnings'][0]}[/bold yellow]" in logged
    capsys.readouterr()
    print_plain(
        logged[logged.index(f"[bold yellow]warning: {fitted['warnings'][0]}[/bold yellow]")]
    )
    assert (
        capsys.readouterr().out == f"warning: {fitted['warnings'][0]}\n"
    )  # the API's log: no markup
    shown = budget_table({"steps": [{"checks": result.checks}]})[2]  # report.md/html's
    assert shown[:2] == fitted["warnings"]
    assert shown[2].startswith("The budget was reported on 3 test frames from only 3 sequence")
    # lowered minimums: nothing to say
    quiet, _ = _budget(
        tmp_path, dataset, models, "quiet", {"min_sequences": 3, "min_condition_frames": 1}
    )
    assert quiet.checks["accuracy"]["fitted"]["warnings"] == []
    # a val frame from a sequence the test split holds too: near duplicates on both sides
    test_frame = next(f for f in dataset["frames"] if f.split == "test")
    twin = Frame(**{**test_frame.__dict__, "rel": test_frame.rel.replace("_0", "_9"),
                    "split": "val"})  # fmt: skip
    shared = {
        "frames": [*dataset["frames"], twin],
        "images": {**dataset["images"], twin.rel: dataset["images"][test_frame.rel]},
        "labels": {**dataset["labels"], twin.rel: dataset["labels"][test_frame.rel]},
    }
    result, _ = _budget(tmp_path, shared, models, "shared", {})
    warnings_ = result.checks["accuracy"]["fitted"]["warnings"]
    assert any(
        w.startswith("1 sequence(s) have frames in both the val frames the budget is fitted on")
        and unit_of(test_frame) in w
        for w in warnings_
    ), warnings_


def test_a_budget_that_holds_on_val_but_not_on_test_says_so(
    tmp_path: Path, dataset: dict, models
) -> None:
    # the val and test frames' images (and labels) swapped: on these, the int8 graph agrees
    # better with the float one on val (measured 87 %) than on test (72 %)
    pairs = zip(
        [f.rel for f in dataset["frames"] if f.split == "val"],
        [f.rel for f in dataset["frames"] if f.split == "test"],
        strict=True,
    )
    swap = {a: b for pair in pairs for a, b in (pair, pair[::-1])}
    swapped = {
        "frames": dataset["frames"],
        **{k: {r: dataset[k][swap.get(r, r)] for r in dataset[k]} for k in ("images", "labels")},
    }
    learned, _ = _budget(tmp_path, swapped, models, "learn", {})
    acc = learned.checks["accuracy"]
    fitted, reported = acc["fitted"], acc["reported"]
    assert fitted["pixel_agreement"] > reported["pixel_agreement"]
    between = (fitted["pixel_agreement"] + reported["pixel_agreement"]) / 2
    result, logged = _budget(tmp_path, swapped, models, "split", {"min_pixel_agreement": between})
    acc = result.checks["accuracy"]
    assert acc["fitted"]["holds"] is True and acc["reported"]["holds"] is False
    sentence = (
        "The budget holds on the val frames it was fitted on but NOT on the test frames it is "
        f"reported on: pixel agreement {reported['pixel_agreement']:.4%} < {between:.2%}."
    )
    assert f"[bold yellow]warning: {sentence}[/bold yellow]" in logged  # on the terminal
    # report.md and report.html show budget_table's warnings in bold (test_end_to_end)
    assert sentence in budget_table({"steps": [{"checks": result.checks}]})[2]


def test_int8_is_deterministic(tmp_path: Path, dataset: dict, models) -> None:
    """Two runs of the same quantization, budget search included, write the same bytes."""
    from cmsnet_export.bench import sha256

    runs = []
    for name in ("a", "b"):
        result, _ = _budget(tmp_path, dataset, models, name, {"min_pixel_agreement": 0.95,
                                                              "max_excluded": 6, "batch": 2})  # fmt: skip
        runs.append((sha256(tmp_path / name / "model.int8.onnx"), result.checks))
    (sha_a, checks_a), (sha_b, checks_b) = runs
    assert len(checks_a["accuracy"]["fitted"]["rounds"]) >= 2  # the search ran
    assert sha_a == sha_b
    assert (
        checks_a["accuracy"] == checks_b["accuracy"]
        and checks_a["excluded"] == checks_b["excluded"]
    )


def test_openvino_preset_quantizes_the_stem_and_runs_in_openvino(
    tmp_path: Path, dataset: dict, models
) -> None:
    pytest.importorskip("openvino")
    from cmsnet_export.bench import LoadedModel

    ctx, result = _quantize(tmp_path, dataset, models["argmax"], target="openvino")
    assert result.checks["target"] == "openvino"
    meta = read_metadata(ctx.onnx_path)
    assert meta is not None and meta.target == "openvino" and meta.precision == "int8"
    # unlike the onnxruntime preset, the stem is int8 too (OpenVINO's kernels take the
    # 3-channel conv), and the weights are symmetric
    assert not any(e["reason"].startswith("float_stem") for e in result.checks["excluded"])
    graph = onnx.load(str(ctx.onnx_path))
    producers = {o: n for n in graph.graph.node for o in n.output}
    stem = next(n for n in graph.graph.node if n.name == "/backbone/stem/stem.0/Conv")
    assert producers[stem.input[0]].op_type == "DequantizeLinear"
    assert producers[stem.input[1]].op_type == "DequantizeLinear"
    assert result.checks["qdq"]["weights"]["zero_points_all_zero"]
    # OpenVINO compiles and runs it: labels of the frame's size, classes in range (how many agree
    # with the float graph says nothing on a random-weight network and random images)
    x = normalise_batch(dataset["images"][dataset["frames"][-1].rel][None])
    labels = LoadedModel(ctx.onnx_path, "openvino", None, 1).run(x)[0]
    assert labels.shape == (1, *SIZE) and labels.min() >= 0 and labels.max() < 10


def _int8_mse(x: np.ndarray, low: float, high: float) -> float:
    """The squared error of quantizing ``x`` to uint8 over [low, high], as onnxruntime would."""
    scale = (high - low) / 255
    zero = np.round(-low / scale)
    q = np.clip(np.round(x / scale) + zero, 0, 255)
    return float(np.mean(((q - zero) * scale - x) ** 2))


def test_mse_search_chooses_each_tensors_range_by_its_own_error() -> None:
    """A long-tailed tensor gets clipped, a compact one keeps its extremes, a ReLU output keeps
    0 as its lower end, and the chosen range quantizes the activations with less error than
    min–max (measured on the samples themselves, not on the histogram the search used)."""
    rng = np.random.default_rng(0)
    tailed = np.concatenate([rng.laplace(0, 1, 200_000), rng.laplace(0, 1, 50) * 15])
    compact = rng.uniform(-2, 3, 200_000)
    relu = np.maximum(rng.normal(0.5, 1, 200_000), 0)
    histograms = {}
    for name, x in (("tailed", tailed), ("compact", compact), ("relu", relu)):
        threshold = float(np.abs(x).max())
        hist, edges = np.histogram(x, 2048, range=(-threshold, threshold))
        histograms[name] = (hist, edges.astype(np.float32), x.min(), x.max(), threshold)
    chosen = mse_ranges(histograms, 0, 255, symmetric=False)
    lo, hi = (float(v) for v in chosen["tailed"].range_value)
    assert hi < 0.8 * tailed.max() and lo > 0.8 * tailed.min()
    assert _int8_mse(tailed, lo, hi) < 0.8 * _int8_mse(tailed, tailed.min(), tailed.max())
    lo, hi = (float(v) for v in chosen["compact"].range_value)
    assert lo == pytest.approx(compact.min(), rel=0.05) and hi == pytest.approx(
        compact.max(), rel=0.05
    )
    lo, hi = (float(v) for v in chosen["relu"].range_value)
    assert lo == 0.0 and hi <= relu.max()
    assert _int8_mse(relu, lo, hi) <= _int8_mse(relu, 0.0, relu.max())
    symmetric = mse_ranges(histograms, -127, 127, symmetric=True)
    lo, hi = (float(v) for v in symmetric["tailed"].range_value)
    assert lo == -hi and hi < 0.8 * np.abs(tailed).max()


def test_mse_calibration_in_the_step(tmp_path: Path, dataset: dict, models) -> None:
    ctx, result = _quantize(
        tmp_path, dataset, models["argmax"], calibration={"frames": 4, "method": "mse"}
    )
    assert result.checks["calibration"]["method"] == "mse"
    graph = onnx.load(str(ctx.onnx_path))
    assert any(n.op_type == "QuantizeLinear" for n in graph.graph.node)
    assert result.checks["int8_arithmetic"]["exact"]


def test_float_islands_are_priced_against_the_graph_fully_int8(
    tmp_path: Path, dataset: dict, models
) -> None:
    _, result = _quantize(
        tmp_path,
        dataset,
        models["argmax"],
        exclude=["/backbone/blocks.5/conv/conv.2/conv.2.0/Conv", "/backbone/blocks.9/*"],
    )
    cost = result.checks["float_island_cost"]
    assert "/backbone/blocks.5/conv/conv.2/conv.2.0/Conv" in cost["nodes"]
    # the same graph with and without the islands, both timed in one interleaved loop
    assert cost["convs_in_float"]["artifact"] > cost["convs_in_float"]["fully_int8"]
    assert cost["artifact_p50_ms"] > 0 and cost["fully_int8_p50_ms"] > 0
    # the report rounds the medians to 0.01 ms and the ratio of the unrounded ones to 0.001: at
    # this size (about 0.5 ms) the rounded medians alone can move their ratio by over 1 %
    artefact, full, half = cost["artifact_p50_ms"], cost["fully_int8_p50_ms"], 0.005
    assert (artefact - half) / (full + half) - 5e-4 <= cost["slowdown"]
    assert cost["slowdown"] <= (artefact + half) / (full - half) + 5e-4
    (tmp_path / "plain").mkdir()
    _, plain = _quantize(tmp_path / "plain", dataset, models["argmax"])
    assert (
        "float_island_cost" not in plain.checks
    )  # only the preset's stem in float: nothing to price
