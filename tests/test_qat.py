"""Quantization-aware fine-tuning: the int8 graph trained towards its float graph, through the
CLI, on the shipped, trained CM3 at a quarter of its input size. Weights are quantized per
tensor here so that int8 costs enough to recover at this size (per channel, the trained network
at 121×193 barely moves; a random network's rounding errors are chaotic, nothing to learn)."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from conftest import shipped_cm3_at, write_recipe
from onnx import helper, numpy_helper

from cmsnet_export.artefact_metadata import prepare_input, read_metadata
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.data.synth import generate
from cmsnet_export.runtimes import OpenVinoPredictor, OrtPredictor

HAS_OPENVINO = importlib.util.find_spec("openvino") is not None
QUARTER = (121, 193)
EXACT = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"
QAT = (
    "qat: {epochs: 3, batch_size: 2, optimizer: adam, lr: 0.00002, crop: null, keep_best: true, "
    "val: {split: val, count: 4}}"
)
BC = "calibration: {frames: 4}, per_channel: false, bias_correction: true"
STEPS = {
    "qat": EXACT + f"  - quantize: {{calibration: {{frames: 4}}, per_channel: false, {QAT}}}\n",
    "ptq": EXACT + "  - quantize: {calibration: {frames: 4}, per_channel: false}\n",  # no QAT
    # the same int8 graph with bias correction, written without and with (one epoch of) QAT
    "ptq_bc": EXACT + f"  - quantize: {{{BC}}}\n",
    "qat_bc": EXACT + f"  - quantize: {{{BC}, {QAT.replace('epochs: 3', 'epochs: 1')}}}\n",
    "qat_trt": EXACT
    + "  - quantize: {target: tensorrt, calibration: {frames: 4, method: minmax}, "
    + f"per_channel: false, {QAT.replace('epochs: 3', 'epochs: 1')}}}\n",
}


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("qat")
    return {
        "base": base,
        "checkpoint": shipped_cm3_at(QUARTER, base),
        "data": generate(base / "tree", frames=24, seed=5, size=QUARTER, progress=False),
    }


@pytest.fixture(scope="module")
def runs(setup: dict[str, Path]) -> dict[str, tuple[Path, dict]]:
    out = {}
    for name, steps in STEPS.items():
        recipe = write_recipe(
            setup["base"] / f"{name}.yaml", setup["checkpoint"], setup["data"], steps
        )
        main([str(recipe), "--out", str(setup["base"] / "out")])
        folder = setup["base"] / "out" / name
        out[name] = (folder, json.loads((folder / "report.json").read_text()))
    return out


def _quantize(report: dict) -> dict:
    return next(s for s in report["steps"] if s["name"] == "quantize")["checks"]


def test_qat_lowers_the_kl_to_the_float_graph_on_held_out_frames(runs) -> None:
    qat = _quantize(runs["qat"][1])["qat"]
    history = qat["val"]
    assert [row["epoch"] for row in history] == [0, 1, 2, 3]  # epoch 0: the calibrated graph
    assert len(qat["epoch_seconds"]) == 3 and qat["cpu_seconds"] > 0
    kept = next(row for row in history if row["epoch"] == qat["kept_epoch"])
    # fitted on train frames, measured on val frames the training never saw (measured on an
    # AMD EPYC Zen 5, 2026-12-24: KL 0.0022 → 0.0011, kept epoch 2, for the onnxruntime preset)
    assert kept["kl"] < 0.8 * history[0]["kl"], history
    assert qat["scales_learned"] > 50 and qat["max_scale_change"] > 0


def _session(
    model: onnx.ModelProto, outputs: list[str], as_written: bool = False
) -> ort.InferenceSession:
    """``model`` in ONNX Runtime (one thread) with ``outputs`` as its outputs; ``as_written``:
    op by op, what a TensorRT engine computes from its Q/DQ (ONNX Runtime's fused kernels
    compute another network from the TensorRT placement: KL 0.0020 against 0.0015)."""
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    del copy.graph.output[:]
    copy.graph.output.extend(onnx.ValueInfoProto(name=n) for n in outputs)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    if as_written:
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    return ort.InferenceSession(copy.SerializeToString(), options, ["CPUExecutionProvider"])


def _run_frames(
    session: ort.InferenceSession, x: np.ndarray, names: list[str]
) -> dict[str, np.ndarray]:
    """Each named output over the frames ``x``, one frame at a time (the batch is static)."""
    name = session.get_inputs()[0].name
    runs = [session.run(names, {name: x[i : i + 1]}) for i in range(len(x))]
    return {n: np.concatenate([r[j] for r in runs]) for j, n in enumerate(names)}


def _logits(path: Path, images: np.ndarray, as_written: bool = False) -> np.ndarray:
    """The file's logits in ONNX Runtime: the tensor its final Resize upsamples to the input
    size (what QAT distils), per frame."""
    model = onnx.load(str(path))
    final = [n for n in model.graph.node if n.op_type == "Resize"][-1]
    metadata = read_metadata(path)
    assert metadata is not None
    x = prepare_input(images, metadata.input)
    logits = final.input[0]
    session = _session(model, [logits], as_written)
    return _run_frames(session, x, [logits])[logits].astype(np.float64)


def _log_softmax(x: np.ndarray) -> np.ndarray:
    x = x - x.max(axis=1, keepdims=True)
    return x - np.log(np.exp(x).sum(axis=1, keepdims=True))


@pytest.mark.parametrize("name", ["qat", "qat_trt"])
def test_the_written_qat_artefact_has_the_kl_the_report_says(runs, setup, name: str) -> None:
    """The held-out KL of the written model.int8.onnx to model.onnx, computed here in ONNX
    Runtime op by op (the Q/DQ graph as ONNX defines it) on the val frames the fine-tune
    measured, is the file's KL the report gives, and for the onnxruntime preset it is at most
    0.8 of the KL of the same graph written without QAT (the report's "before", checked here
    against that file: ``ptq`` is the same recipe without ``qat``).

    The report's file figures, not the replay's per-epoch ones, carry the claim: writing the
    trained graph recomputes each scale from its learned range (an ulp off) and each bias on the
    new scales, and at this size, per tensor, one flipped value grows through the network,
    differently on each CPU's kernels (the onnxruntime preset's file was 16 % below the replay's
    kept epoch on an AMD EPYC Zen 5 with VNNI, 2026-12-24, and 46 % above it on a Zen 3, AVX2
    only, 2026-12-25). Measured on the Zen 5 (2026-12-25): the file 0.00219 → 0.00096 (the replay
    0.00219 → 0.00115); written from the pre-QAT weights with the learned ranges, 0.00212, which
    fails. The tensorrt preset's file went 0.00154 → 0.00176 there, one epoch making it worse
    while its replay went 0.00215 → 0.00171: the report's note must say so whenever it happens."""
    folder, report = runs[name]
    file_kl = _quantize(report)["qat"]["file_kl"]
    frames = scan_kamino(setup["data"]).split("val")[:4]  # the recipe's val: {count: 4}
    _, images, _ = load_frames(frames, QUARTER)
    kl = _kl(folder, images)
    assert kl == pytest.approx(file_kl["after"], rel=0.02), (kl, file_kl)
    warned = any("no closer to the float graph" in note for note in report["notes"])
    assert warned == (file_kl["after"] >= file_kl["before"]), (file_kl, report["notes"])
    if name == "qat":
        before = _kl(runs["ptq"][0], images)
        assert before == pytest.approx(file_kl["before"], rel=0.02), (before, file_kl)
        assert kl < 0.8 * before, (kl, before)


def test_the_replay_qat_starts_from_is_the_int8_graph_it_was_given(runs, setup) -> None:
    """Epoch 0 of QAT's record is the torch replay of the bias-corrected int8 graph measured
    against the float graph: it equals the KL computed here of the same graph written without
    QAT, evaluated op by op in ONNX Runtime, up to float32 summation order: torch's conv and
    ONNX Runtime's add in another order, which flips 3e-5 of one block's values, and the flips
    grow (measured 2026-12-24, AMD EPYC Zen 5: 7 % apart; without bias correction 1e-6). With
    the bias-corrected float graph as the teacher, as until 2026-12-24, 75 % off."""
    qat = _quantize(runs["qat_bc"][1])["qat"]
    frames = scan_kamino(setup["data"]).split("val")[:4]
    _, images, _ = load_frames(frames, QUARTER)
    kl = _kl(runs["ptq_bc"][0], images)
    assert qat["val"][0]["kl"] == pytest.approx(kl, rel=0.1), (kl, qat["val"])


def _kl(folder: Path, images: np.ndarray) -> float:
    """The mean per-pixel KL of ``folder``'s model.int8.onnx (op by op) to its model.onnx."""
    student = _log_softmax(_logits(folder / "model.int8.onnx", images, as_written=True))
    teacher = _log_softmax(_logits(folder / "model.onnx", images))
    per_frame = (np.exp(teacher) * (teacher - student)).sum(axis=1).mean(axis=(1, 2))
    return float(per_frame.mean())


def test_the_written_qat_artefact_holds_the_trained_weights(runs) -> None:
    """The int8 weights of the written file against the pre-QAT quantization of the float
    graph's weights, computed here (onnxruntime preset: 7-bit symmetric, per tensor here,
    scale max|w| / 64): training moved many of them, in nearly every conv, by one step at
    most (Adam at lr 2e-5 for 27 steps moves a weight far less than a step). Measured
    (2026-12-24): 2.0 % of the weights in 51 of 53 convs; the file written from the pre-QAT
    weights moves none."""
    folder, _ = runs["qat"]
    fp32 = {
        i.name: numpy_helper.to_array(i)
        for i in onnx.load(str(folder / "model.onnx")).graph.initializer
    }
    int8 = onnx.load(str(folder / "model.int8.onnx"))
    inits = {i.name: numpy_helper.to_array(i) for i in int8.graph.initializer}
    convs = moved = weights = 0
    changed = []
    for node in int8.graph.node:
        if node.op_type != "DequantizeLinear" or node.input[0] not in inits:
            continue
        stored = inits[node.input[0]]
        if stored.dtype != np.int8 or stored.ndim != 4:
            continue
        w = fp32[node.input[0].removesuffix("_quantized")].astype(np.float64)
        before = np.clip(np.rint(w / (np.abs(w).max() / 64)), -64, 64)
        step = np.abs(stored.astype(np.int64) - before)
        assert step.max() <= 1, node.input[0]
        convs += 1
        moved += int(step.sum())
        weights += step.size
        if step.any():
            changed.append(node.input[0])
    assert convs > 50
    assert len(changed) >= 0.9 * convs, (len(changed), convs)
    assert moved >= 0.005 * weights, (moved, weights)


@pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed (the [openvino] extra)")
def test_qat_artefact_runs_alike_in_onnxruntime_and_openvino(runs, setup) -> None:
    folder, _ = runs["qat"]
    _, images, _ = load_frames(scan_kamino(setup["data"]).frames, QUARTER)
    artefact = folder / "model.int8.onnx"
    ort_labels = OrtPredictor(artefact, threads=1)(images)
    ov_labels = OpenVinoPredictor(artefact, threads=1)(images)
    assert len(np.unique(ort_labels)) >= 3
    assert float((ort_labels == ov_labels).mean()) >= 0.99


def test_qat_tensorrt_artefact_keeps_the_presets_invariants(runs) -> None:
    folder, report = runs["qat_trt"]
    graph = onnx.load(str(folder / "model.int8.onnx"))
    inits = {i.name: onnx.numpy_helper.to_array(i) for i in graph.graph.initializer}
    qdq = [n for n in graph.graph.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    zero_points = [inits[n.input[2]] for n in qdq if len(n.input) > 2]
    assert zero_points and all((z == 0).all() for z in zero_points)
    producers = {o: n for n in graph.graph.node for o in n.output}
    adds = [n for n in graph.graph.node if n.op_type == "Add"]
    assert adds and all(producers[i].op_type == "DequantizeLinear" for n in adds for i in n.input)
    assert not any(v.dtype == np.int8 and v.ndim == 4 for v in inits.values())
    assert _quantize(report)["qdq"]["activations"]["zero_points_all_zero"]


def test_qat_resumes_after_an_interrupt_to_the_same_artefact(
    runs, setup, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder, report = runs["qat"]
    qat = _quantize(report)["qat"]
    per_epoch, calls = qat["steps"] // 3, []
    real_step = torch.optim.Adam.step

    def interrupted(self, *args, **kwargs):  # Ctrl-C in the second epoch
        calls.append(1)
        if len(calls) == per_epoch + 2:
            raise KeyboardInterrupt
        return real_step(self, *args, **kwargs)

    recipe = write_recipe(
        setup["base"] / "killed.yaml", setup["checkpoint"], setup["data"], STEPS["qat"]
    )
    out = setup["base"] / "resumed"
    monkeypatch.setattr(torch.optim.Adam, "step", interrupted)
    with pytest.raises(SystemExit) as stopped:
        main([str(recipe), "--out", str(out)])
    assert stopped.value.code == 130 and not (out / "killed").exists()
    assert len(list((out / ".killed.resume").glob("finetune-*.pt"))) == 1
    monkeypatch.setattr(torch.optim.Adam, "step", real_step)
    main([str(recipe), "--out", str(out)])
    again = _quantize(json.loads((out / "killed" / "report.json").read_text()))["qat"]
    assert again["resumed_from_step"] == per_epoch and qat["resumed_from_step"] == 0
    assert [r["kl"] for r in again["val"]] == [r["kl"] for r in qat["val"]]
    # the same training, so the same int8 graph, byte for byte (the metadata names the recipe)
    assert _graph_bytes(out / "killed" / "model.int8.onnx") == _graph_bytes(
        folder / "model.int8.onnx"
    )


def _graph_bytes(path: Path) -> bytes:
    model = onnx.load(str(path))
    del model.metadata_props[:]
    return model.SerializeToString()


@pytest.mark.parametrize(
    ("option", "key"),
    [
        ("{epochs: 0}", "qat.epochs"),
        ("{recalibrate_bn: 2}", "recalibrate_bn"),
        ("{lr: -1}", "qat.lr"),
    ],
)
def test_a_bad_qat_option_is_one_clear_error(
    setup, option: str, key: str, capsys: pytest.CaptureFixture[str]
) -> None:
    steps = EXACT + f"  - quantize: {{qat: {option}}}\n"
    recipe = write_recipe(setup["base"] / "bad.yaml", setup["checkpoint"], setup["data"], steps)
    with pytest.raises(SystemExit) as exc:
        main([str(recipe), "--out", str(setup["base"] / "bad-out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and key in err and "Traceback" not in err
    assert not (setup["base"] / "bad-out" / "bad").exists()


@pytest.fixture(scope="module", params=[False, True], ids=["per_tensor", "per_channel"])
def adaround_run(request: pytest.FixtureRequest, setup) -> tuple[Path, dict, bool]:
    """AdaRound with per-tensor weights and with per-channel ones (the default)."""
    per_channel = request.param
    name = f"ada_{'channel' if per_channel else 'tensor'}"
    steps = EXACT + (
        f"  - quantize: {{calibration: {{frames: 8}}, per_channel: {str(per_channel).lower()}, "
        "adaround: {iterations: 60, frames: 8, crop: null}}\n"
    )
    recipe = write_recipe(setup["base"] / f"{name}.yaml", setup["checkpoint"], setup["data"], steps)
    main([str(recipe), "--out", str(setup["base"] / "out")])
    folder = setup["base"] / "out" / name
    return folder, json.loads((folder / "report.json").read_text()), per_channel


@dataclass
class _Rounded:
    """One int8 conv of the written file, against nearest rounding computed here."""

    x: str  # the conv's input (a DequantizeLinear output)
    y: str  # the float graph's output of the same conv
    attrs: dict
    adaround: np.ndarray  # the file's integers × its scale
    nearest: np.ndarray  # nearest rounding of the float weight × that scale
    bias: np.ndarray | None
    moved: int


def _rounded_convs(folder: Path, per_channel: bool) -> tuple[dict[str, _Rounded], onnx.ModelProto]:
    """Every int8 conv of model.int8.onnx, its weights set against model.onnx's float ones on
    the onnxruntime preset's grid (7-bit symmetric: scale max|w| / 64, per output channel or
    per tensor, computed here and checked to be the file's); and the file with nearest
    rounding in place of its integers."""
    int8, fp32 = onnx.load(str(folder / "model.int8.onnx")), onnx.load(str(folder / "model.onnx"))
    inits = {i.name: numpy_helper.to_array(i) for i in int8.graph.initializer}
    floats = {i.name: numpy_helper.to_array(i) for i in fp32.graph.initializer}
    float_convs = {n.name: n for n in fp32.graph.node}
    producer = {o: n for n in int8.graph.node for o in n.output}
    nearest_file = onnx.ModelProto()
    nearest_file.CopyFrom(int8)
    by_name = {i.name: i for i in nearest_file.graph.initializer}
    out = {}
    for conv in int8.graph.node:
        dq = producer.get(conv.input[1]) if conv.op_type == "Conv" else None
        if dq is None or dq.op_type != "DequantizeLinear" or dq.input[0] not in inits:
            continue
        stored, scale = inits[dq.input[0]], inits[dq.input[1]]
        original = float_convs[conv.name]
        w = floats[original.input[1]]  # float32, as ONNX Runtime divides
        amax = np.abs(w).reshape(len(w), -1).max(axis=1) if per_channel else np.abs(w).max()
        ours = (amax / np.float32(64)).astype(np.float32)
        assert scale.shape == np.shape(ours), conv.name
        np.testing.assert_allclose(scale, ours, rtol=1e-6, err_msg=conv.name)
        s = np.reshape(scale, (-1, 1, 1, 1)) if per_channel else scale
        steps = w / s
        nearest = np.clip(np.rint(steps), -64, 64)
        q = stored.astype(np.float32)
        assert np.all((q == np.floor(steps)) | (q == np.ceil(steps))), conv.name  # a grid neighbour
        by_name[dq.input[0]].CopyFrom(numpy_helper.from_array(nearest.astype(np.int8), dq.input[0]))
        out[conv.name] = _Rounded(
            x=conv.input[0],
            y=original.output[0],
            attrs={a.name: helper.get_attribute_value(a) for a in conv.attribute},
            adaround=(q * s).astype(np.float32),
            nearest=(nearest * s).astype(np.float32),
            bias=_file_bias(conv, producer, inits),
            moved=int((q != nearest).sum()),
        )
    return out, nearest_file


def _file_bias(conv: onnx.NodeProto, producer: dict, inits: dict) -> np.ndarray | None:
    """The bias the int8 file adds: its int32 values × their scale, as DequantizeLinear reads
    them (the float graph's bias is not on that grid)."""
    if len(conv.input) < 3 or not conv.input[2]:
        return None
    dq = producer[conv.input[2]]
    assert dq.op_type == "DequantizeLinear" and inits[dq.input[0]].dtype == np.int32, conv.name
    return (inits[dq.input[0]].astype(np.float64) * inits[dq.input[1]]).astype(np.float32)


def _conv(x: np.ndarray, weight: np.ndarray, bias: np.ndarray | None, attrs: dict) -> np.ndarray:
    top, left, bottom, right = attrs.get("pads", [0, 0, 0, 0])
    return F.conv2d(
        F.pad(torch.from_numpy(x), (left, right, top, bottom)),
        torch.from_numpy(weight),
        None if bias is None else torch.from_numpy(bias),
        stride=attrs.get("strides", [1, 1]),
        dilation=attrs.get("dilations", [1, 1]),
        groups=attrs.get("group", 1),
    ).numpy()


def test_adaround_writes_its_rounding_and_lowers_each_layers_error(adaround_run, setup) -> None:
    """AdaRound moves weights only between the two grid points around each float weight and
    lowers the output error it optimises, on frames held out of the fit. Checked on the written
    file, not on the report's word: its integers differ from nearest rounding (computed here,
    with the file's scales recomputed here) in exactly as many weights per conv as the report
    says AdaRound moved; and each conv's held-out output error, recomputed here in ONNX Runtime
    and torch over the whole held-out maps (input: the int8 network with nearest rounding, as
    AdaRound fits it; target: the float graph's conv output), is lowered as the report says
    (measured: totals within 1.3 %, the ratio of the totals within 0.006). A file written with
    nearest rounding moves none and lowers nothing."""
    folder, report, per_channel = adaround_run
    quantize = _quantize(report)
    record = quantize["adaround"]
    layers = {r["node"]: r for r in record["layers"]}
    assert record["frames_held_out"] >= 1 and record["convs"] == len(layers) > 30
    assert record["convs_improved"] > len(layers) // 2
    convs, nearest_file = _rounded_convs(folder, per_channel)
    assert set(convs) == set(layers)
    assert {n: c.moved for n, c in convs.items()} == {
        n: r["weights_moved"] for n, r in layers.items()
    }
    assert sum(c.moved for c in convs.values()) > 0
    # the held-out frames: the last quarter of the first `frames` calibration frames
    calibration = quantize["calibration"]["frames"][:8]
    held = calibration[-record["frames_held_out"] :]
    by_rel = {f.rel: f for f in scan_kamino(setup["data"]).frames}
    _, images, _ = load_frames([by_rel[r] for r in held], QUARTER)
    metadata = read_metadata(folder / "model.int8.onnx")
    assert metadata is not None
    x = prepare_input(images, metadata.input)
    inputs = sorted({c.x for c in convs.values()})
    targets = sorted({c.y for c in convs.values()})
    fed = _run_frames(_session(nearest_file, inputs), x, inputs)
    wanted = _run_frames(_session(onnx.load(str(folder / "model.onnx")), targets), x, targets)
    ours = {"nearest": 0.0, "adaround": 0.0}
    said = {"nearest": 0.0, "adaround": 0.0}
    for name, conv in convs.items():
        for kind in ours:
            got = _conv(fed[conv.x], getattr(conv, kind), conv.bias, conv.attrs)
            ours[kind] += float(((got - wanted[conv.y]).astype(np.float64) ** 2).mean())
            said[kind] += layers[name][f"held_out_mse_{kind}"]
    for kind in ours:  # the report samples output positions; here every one
        assert ours[kind] == pytest.approx(said[kind], rel=0.05), (kind, ours, said)
    ratio = ours["adaround"] / ours["nearest"]
    assert ratio < 0.98, ours
    assert ratio == pytest.approx(said["adaround"] / said["nearest"], abs=0.02), (ours, said)


def test_adaround_and_qat_together_are_refused(setup, capsys: pytest.CaptureFixture[str]) -> None:
    steps = EXACT + f"  - quantize: {{adaround: {{iterations: 10}}, {QAT}}}\n"
    recipe = write_recipe(setup["base"] / "both.yaml", setup["checkpoint"], setup["data"], steps)
    with pytest.raises(SystemExit) as exc:
        main([str(recipe), "--out", str(setup["base"] / "both-out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "both.yaml" in err and "adaround and qat" in err and "Traceback" not in err


def test_adaround_fits_each_layer_with_the_bias_the_file_adds(adaround_run) -> None:
    """The bias each layer's rounding is fitted with (``QdqNetwork.conv_bias``) is the file's:
    its int32 values × their scale, not the float graph's bias half a step away."""
    from cmsnet_export.quantization.qdq_torch import QdqNetwork
    from cmsnet_export.quantization.weights import WeightGrid

    folder, _, per_channel = adaround_run
    int8 = onnx.load(str(folder / "model.int8.onnx"))
    fp32 = onnx.load(str(folder / "model.onnx"))
    weights = {i.name: numpy_helper.to_array(i) for i in fp32.graph.initializer}
    student = QdqNetwork(int8, weights, WeightGrid(7, True, per_channel), QUARTER)
    inits = {i.name: numpy_helper.to_array(i) for i in int8.graph.initializer}
    producer = {o: n for n in int8.graph.node for o in n.output}
    nodes = {n.name: n for n in int8.graph.node}
    checked = 0
    for name in student.conv_nodes:
        want = _file_bias(nodes[name], producer, inits)
        if want is None:
            continue
        step = inits[producer[nodes[name].input[2]].input[1]]  # the int32 grid's step
        got = student.conv_bias(name)
        assert got is not None, name
        off = np.abs(got.detach().numpy().astype(np.float64) - want) / step
        assert off.max() < 1e-3, (name, off.max())
        checked += 1
    assert checked > 30
