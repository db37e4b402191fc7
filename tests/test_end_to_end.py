"""What a user gets from each kind of artefact, through the CLI on a small input.

One module-scoped run per artefact kind (INT8 for ONNX Runtime with a budget that binds, FP16,
INT8 for TensorRT with its calibration cache) serves every assertion below, so the suite pays for
each recipe once. The TensorRT cache is checked against the format read independently here, from
the FP32 graph's own activations, not through the project's cache reader.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import re
import struct
from collections import Counter
from html import escape
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from conftest import confusion, mean_iou, sensitive_cm3, write_recipe

from cmsnet_export.checkpoint import load_checkpoint, save_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, normalise_batch, scan_kamino
from cmsnet_export.quantization.tensorrt_standin import stand_in
from cmsnet_export.report.compare import Constraints, compare
from cmsnet_export.report.format import pp_interval, signed
from cmsnet_export.verify import verify

HAS_OPENVINO = importlib.util.find_spec("openvino") is not None
SIZE = (65, 97)  # conftest's TINY_INPUT, the sensitive CM3's input
EXACT = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"
STEPS = {
    # the budget binds on the sensitive CM3: fully int8 it labels about 88–90 % of the val
    # frame's pixels as the float graph does (the BN statistics' rounding moves it), so the
    # fallback has to keep nodes in float to reach 97 %
    "int8": EXACT + "  - quantize: {calibration: {frames: 4}, bias_correction: true, "
    "accuracy: {max_miou_drop: 100.0, min_pixel_agreement: 0.97, max_excluded: 400, batch: 24}}\n",
    # a user exclusion in the middle of the backbone: a float island between int8 neighbours
    "islands": EXACT + "  - quantize: {calibration: {frames: 4}, "
    "exclude: [/model/backbone/blocks.5/conv/conv.2/conv.2.0/Conv]}\n",
    "fp16": EXACT + "  - fp16: {}\n",
    "trt": EXACT + "  - quantize: {target: tensorrt, calibration: {frames: 4, method: minmax}, "
    "tensorrt_calibration_cache: true, tensorrt_version: 10.14.1}\n",
}


@pytest.fixture(scope="module")
def runs(tiny_data: Path, tmp_path_factory: pytest.TempPathFactory):
    """name → (artefact folder, report.json) for each artefact kind."""
    base = tmp_path_factory.mktemp("e2e")
    checkpoint = save_checkpoint(sensitive_cm3(), base / "cm3.safetensors")
    out: dict[str, tuple[Path, dict]] = {}
    for name, steps in STEPS.items():
        recipe = write_recipe(base / f"{name}.yaml", checkpoint, tiny_data, steps)
        main([str(recipe), "--out", str(base / "artifacts")])
        folder = base / "artifacts" / name
        out[name] = (folder, json.loads((folder / "report.json").read_text()))
    return out


def _step(report: dict, name: str) -> dict:
    return next(s for s in report["steps"] if s["name"] == name)


def test_int8_budget_is_fitted_on_val_and_reported_on_test(runs, tiny_data: Path) -> None:
    folder, report = runs["int8"]
    acc = _step(report, "quantize")["checks"]["accuracy"]
    fitted, reported = acc["fitted"], acc["reported"]
    assert (fitted["split"], reported["split"]) == ("val", "test")
    assert fitted["frames"] and reported["frames"] == report["data"]["eval_frames"]
    assert not set(fitted["frames"]) & set(reported["frames"])
    calibration = _step(report, "quantize")["checks"]["calibration"]["frames"]
    assert not set(calibration) & (set(fitted["frames"]) | set(reported["frames"]))
    # the budget bound: fully int8 missed it, the fallback kept nodes in float until it held
    first, last = fitted["rounds"][0], fitted["rounds"][-1]
    assert first["excluded"] == 0 and first["pixel_agreement"] < 0.97
    assert last["excluded"] > 0 and last["pixel_agreement"] >= 0.97 and fitted["holds"] is True
    # what the eval split says is reported as measured (the written int8 file against the float
    # graph, recomputed here in ONNX Runtime on the frames it names, against their ground
    # truth), with the verdict that follows from it
    by_rel = {f.rel: f for f in scan_kamino(tiny_data).frames}
    _, images, truth = load_frames([by_rel[r] for r in reported["frames"]], SIZE)
    labels = {name: _labels(folder / name, images) for name in ("model.onnx", "model.int8.onnx")}
    k = len(report["accuracy"]["bootstrap"]["classes"])
    miou = {name: mean_iou(confusion(truth, got, k)) for name, got in labels.items()}
    agreement = float((labels["model.onnx"] == labels["model.int8.onnx"]).mean())
    drop = 100 * (miou["model.onnx"] - miou["model.int8.onnx"])
    assert reported["pixel_agreement"] == pytest.approx(agreement, abs=1e-12)
    assert reported["miou_drop_pp"] == pytest.approx(drop, abs=1e-9)
    missed = [drop > 100.0, agreement < 0.97]
    assert reported["holds"] is (not any(missed)) and len(reported["missed"]) == sum(missed)


def test_int8_reports_name_what_stayed_in_float_and_why(runs) -> None:
    folder, report = runs["int8"]
    excluded = _step(report, "quantize")["checks"]["excluded"]
    auto = [e for e in excluded if e["reason"].startswith("accuracy budget")]
    assert auto and all("fitted on val" in e["reason"] for e in auto)
    md = (folder / "report.md").read_text()
    html = (folder / "report.html").read_text()
    for entry in excluded:
        node = entry.get("node") or f"{entry['pattern']} ({len(entry['nodes'])} nodes)"
        assert f"`{node}`: {entry['reason']}" in md
        assert f"{node}: {entry['reason']}" in html
    assert re.search(r"\| fitted on \| val \| \d+ \|", md)
    assert re.search(r"\| reported on \| test \| \d+ \|", md)
    fitted = _step(report, "quantize")["checks"]["accuracy"]["fitted"]
    assert "fitted on val: " + ", ".join(fitted["frames"]) in md


def test_fp16_and_tensorrt_artefacts_keep_their_files(runs) -> None:
    _, fp16 = runs["fp16"]
    assert fp16["precision"] == "fp16" and fp16["artifact"] == "model.fp16.onnx"
    assert set(fp16["files"]) == {"model.fp16.onnx", "model.onnx"}
    _, trt = runs["trt"]
    assert set(trt["files"]) >= {"model.int8.onnx", "calibration.cache", "dynamic_range.txt"}
    quant = _step(trt, "quantize")["checks"]
    assert quant["target"] == "tensorrt" and quant["qdq"]
    assert quant["tensorrt_calibration_cache"]["header"] == "TRT-101401-EntropyCalibration2"


@pytest.mark.parametrize("name", list(STEPS))
def test_verify_passes_on_each_artefact(
    name: str, runs, tiny_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """verify's mIoU is the written file's on the report's verification frames, recomputed here
    in a plain ONNX Runtime session against the frames' ground truth; the report's record is
    that figure too. The TensorRT Q/DQ file is scored as the engine computes it (docs: FP16
    float layers), by the stand-in tests/test_tensorrt_standin.py checks against NumPy, op by op."""
    folder, report = runs[name]
    record = report["verification"]
    by_rel = {f.rel: f for f in scan_kamino(tiny_data).frames}
    _, images, truth = load_frames([by_rel[r] for r in record["frames"]], SIZE)
    artefact = folder / report["artifact"]
    if name == "trt":
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        engine = stand_in(onnx.load(str(artefact)), fp16=True).SerializeToString()
        labels = _labels(engine, images, options)
    else:
        labels = _labels(artefact, images)
    k = len(report["accuracy"]["bootstrap"]["classes"])
    ours = mean_iou(confusion(truth, labels, k))
    main(["verify", str(folder)])
    assert f"mIoU {100 * ours:.2f} % on {len(images)} frames" in capsys.readouterr().err
    assert verify(folder)["miou_measured"] == pytest.approx(ours, abs=1e-12)
    assert record["miou"] == pytest.approx(ours, abs=1e-12)


def test_compare_reads_the_real_reports(runs, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    main(["compare", *(str(f / "report.json") for f, _ in runs.values()), "--json"])
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)["rows"]}
    assert set(rows) == set(runs)
    for name, (_, report) in runs.items():
        row = rows[name]
        assert row["precision"] == report["precision"]
        assert row["miou_drop_pp"] == report["accuracy"]["miou_drop_pp"]
        assert row["fps_1"] == report["latency"]["artifact"]["1"]["fps"]
        assert row["sha256"] == report["artifact_sha256"]


def test_the_condition_bound_on_the_real_reports(runs) -> None:
    """compare's --max-condition-drop on reports the pipeline wrote (per-condition drops,
    their intervals and the per-sequence counts as the run stored them), not hand-made dicts."""
    paths = [str(f / "report.json") for f, _ in runs.values()]
    worst = {}
    for name, (_, report) in runs.items():
        drops = report["accuracy"]["per_condition_drop_pp"]
        tag = max(sorted(drops), key=lambda t: drops[t])
        worst[name] = (tag, drops[tag])
    values = sorted({d for _, d in worst.values()})
    assert len(values) >= 2, worst
    limit = round((values[-1] + values[-2]) / 2, 4)  # binds on the worst variant(s) only
    decision = compare(paths, Constraints(max_condition_drop=limit))["decision"]
    failing = [n for n, (_, d) in worst.items() if d > limit]
    assert failing and decision["best"] not in failing
    for name in failing:
        tag, drop = worst[name]
        bounds = runs[name][1]["accuracy"]["intervals"]["per_condition_drop_pp"][tag]
        spread = f"; 90 % interval [{signed(bounds[0])}, {signed(bounds[1])}]" if bounds else ""
        assert decision["lost"][name].startswith(
            f"fails --max-condition-drop {limit:g}: drops {drop:.2f} pp in {tag} "
            f"({drop - limit:.2f} pp over{spread})"
        ), decision["lost"][name]
    # the reports were scored on the same frames: every other variant's mIoU is paired with the
    # pick's, and the point difference is the one the two reports state
    miou = {n: r["accuracy"]["artifact"]["miou"] for n, (_, r) in runs.items()}
    decided: list[str] = []
    for name, versus in decision["differences"].items():
        assert versus["difference_pp"] == pytest.approx(
            100 * (miou[name] - miou[decision["best"]]), abs=1e-9
        )
        # the interval and the tie against the bootstrap distribution enumerated exactly here
        # from the per-sequence counts the two reports keep (not the package's resampling)
        values, probs = _exact_paired_difference(runs[name][1], runs[decision["best"]][1])
        cdf = np.cumsum(probs)

        def quantile(p: float, values: np.ndarray = values, cdf: np.ndarray = cdf) -> float:
            return float(values[np.searchsorted(cdf, p - 1e-12)])

        # 2,000 draws: within 2 pp of probability of 5 % and 95 % (and of float rounding)
        low, high = versus["interval"]
        assert quantile(0.03) - 1e-9 <= low <= quantile(0.07) + 1e-9, (name, low, values, cdf)
        assert quantile(0.93) - 1e-9 <= high <= quantile(0.97) + 1e-9, (name, high, values, cdf)
        # the interval holds 0 when at least 5 % of the mass lies on each side of it, 0 itself
        # counted on both (a pair whose differences are often exactly 0 is a tie)
        below, above = float(probs[values <= 0].sum()), float(probs[values >= 0].sum())
        if min(below, above) >= 0.07 or min(below, above) <= 0.03:  # decided: 2,000 draws agree
            assert versus["tied"] is (min(below, above) >= 0.07), (name, below, above)
            decided.append(name)
    assert set(decision["differences"]) == set(runs) - {decision["best"]}
    assert decided  # a pair within 2 pp of the 5 % line may fall either way; the others may not


def _labels(
    path: Path | bytes, images: np.ndarray, options: ort.SessionOptions | None = None
) -> np.ndarray:
    """ONNX Runtime's labels of a float-input graph on camera frames, frame by frame."""
    graph = path if isinstance(path, bytes) else str(path)
    session = ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])
    return np.concatenate(
        [session.run(None, {"image": normalise_batch(im[None])})[0] for im in images]
    )


def _exact_paired_difference(a: dict, b: dict) -> tuple[np.ndarray, np.ndarray]:
    """Every outcome of the paired bootstrap of ``a``'s artefact mIoU minus ``b``'s (pp), with its
    probability, sorted: Rao and Wu's rescaled bootstrap as the reports state it (per stratum of
    n sequences, n − 1 drawn with replacement and weighted n / (n − 1); strata of one sequence
    pooled), enumerated from the per-sequence confusion matrices report.json keeps."""
    ours, theirs = a["accuracy"]["bootstrap"], b["accuracy"]["bootstrap"]
    assert ours["units"] == theirs["units"]  # scored on the same sequences: paired
    units, k = ours["units"], len(ours["classes"])
    size = Counter(u["stratum"] for u in units)
    strata = [u["stratum"] if size[u["stratum"]] > 1 else "" for u in units]
    groups = []
    for stratum in sorted(set(strata)):
        members = [i for i, s in enumerate(strata) if s == stratum]
        n, m = len(members), max(1, len(members) - 1)
        draws = []
        for drawn in itertools.combinations_with_replacement(range(n), m):
            counts = np.bincount(drawn, minlength=n)
            p = math.factorial(m) / math.prod(math.factorial(c) for c in counts) / n**m
            draws.append((counts * n / m, p))
        groups.append((members, draws))
    assert math.prod(len(d) for _, d in groups) <= 100_000, "too many outcomes to enumerate"

    def cells(bootstrap: dict) -> tuple[np.ndarray, np.ndarray]:
        matrices = [
            np.array(c["artifact"].split(), float).reshape(k, k) for c in bootstrap["cells"]
        ]
        return np.array([c["unit"] for c in bootstrap["cells"]]), np.array(matrices)

    (unit_a, cells_a), (unit_b, cells_b) = cells(ours), cells(theirs)
    values, probs = [], []
    for outcome in itertools.product(*(draws for _, draws in groups)):
        weights, p = np.zeros(len(units)), 1.0
        for (members, _), (w, q) in zip(groups, outcome, strict=True):
            weights[members], p = w, p * q
        miou_a = mean_iou(np.tensordot(weights[unit_a], cells_a, axes=1))
        miou_b = mean_iou(np.tensordot(weights[unit_b], cells_b, axes=1))
        values.append(100 * (miou_a - miou_b))
        probs.append(p)
    order = np.argsort(values, kind="stable")
    return np.array(values)[order], np.array(probs)[order]


def test_reports_give_intervals_classes_and_bold_warnings(runs) -> None:
    folder, report = runs["int8"]
    acc = report["accuracy"]
    iv = acc["intervals"]
    assert iv["confidence"] == 0.9 and iv["resamples"] == 2000
    low, high = iv["miou_drop_pp"]
    assert low <= acc["miou_drop_pp"] <= high
    md = (folder / "report.md").read_text()
    html = (folder / "report.html").read_text()
    headline = f"**mIoU drop {pp_interval(acc['miou_drop_pp'], iv['miou_drop_pp'])}**"
    assert headline in md
    assert f"mIoU drop {pp_interval(acc['miou_drop_pp'], iv['miou_drop_pp'])}" in html
    counted = acc["reference"]["classes_counted"]
    assert f"over the {len(counted)} classes in these frames' ground truth" in md
    for tag, scores in acc["reference"]["per_condition"].items():  # the condition table
        assert f"| {tag} | {scores['frames']} |" in md
        assert ", ".join(scores["classes_counted"]) in md
    # the tiny set's val split is one frame: the budget says, in bold, how little that is
    fitted = _step(report, "quantize")["checks"]["accuracy"]["fitted"]
    assert fitted["warnings"] and fitted["sequences"] == 1
    for warning in fitted["warnings"]:
        assert f"**{warning}**" in md
        assert f"<strong>{escape(warning)}</strong>" in html


@pytest.mark.parametrize("name", ["int8", "islands"])
def test_the_reports_accuracy_is_what_the_written_file_scores(runs, tiny_data: Path, name) -> None:
    """The report's accuracy block (the unmodified PyTorch network against the artefact on the
    eval frames: mIoU drop, pixel agreement, each condition's drop and agreement, the
    per-sequence matrices its intervals are drawn from), recomputed here from the checkpoint and
    the written file in ONNX Runtime on the frames the report names, against their ground truth."""
    folder, report = runs[name]
    acc = report["accuracy"]
    by_rel = {f.rel: f for f in scan_kamino(tiny_data).frames}
    frames = [by_rel[r] for r in report["data"]["eval_frames"]]
    _, images, truth = load_frames(frames, SIZE)
    network = load_checkpoint(report["model"]["checkpoint"]).model.eval()
    with torch.inference_mode():
        ours = network(torch.from_numpy(normalise_batch(images))).argmax(1).numpy()
    theirs = _labels(folder / report["artifact"], images)
    k = len(acc["bootstrap"]["classes"])

    def scored(keep: np.ndarray) -> tuple[float, float]:
        miou = [mean_iou(confusion(truth[keep], got[keep], k)) for got in (ours, theirs)]
        return 100 * (miou[0] - miou[1]), float((ours[keep] == theirs[keep]).mean())

    everything = np.ones(len(frames), bool)
    assert (acc["miou_drop_pp"], acc["pixel_agreement"]) == pytest.approx(scored(everything))
    tags = {t for f in frames for t in f.tags}
    assert set(acc["per_condition_drop_pp"]) == set(acc["per_condition_agreement"]) == tags
    for tag in tags:
        drop, agreement = scored(np.array([tag in f.tags for f in frames]))
        assert acc["per_condition_drop_pp"][tag] == pytest.approx(drop), tag
        assert acc["per_condition_agreement"][tag] == pytest.approx(agreement), tag
    # the intervals' resampling units add up to these very frames' confusion matrices
    for who, got in (("reference", ours), ("artifact", theirs)):
        cells = acc["bootstrap"]["cells"]
        total = sum(np.array(c[who].split(), float).reshape(k, k) for c in cells)
        np.testing.assert_array_equal(total, confusion(truth, got, k))


def _read_cache_independently(path: Path) -> tuple[str, dict[str, float]]:
    """TensorRT's calibration cache as its format is documented: a ``TRT-<version>-<calibrator>``
    header, then ``tensor: XXXXXXXX`` lines, the big-endian hex of the float32 scale."""
    header, *lines = path.read_text().splitlines()
    scales = {}
    for line in lines:
        match = re.fullmatch(r"(.+): ([0-9a-f]{8})", line)
        assert match, line
        scales[match[1]] = struct.unpack(">f", bytes.fromhex(match[2]))[0]
    return header, scales


def test_tensorrt_cache_holds_amax_over_127_of_the_models_own_activations(
    runs, tiny_data: Path
) -> None:
    folder, report = runs["trt"]
    header, scales = _read_cache_independently(folder / "calibration.cache")
    assert header == "TRT-101401-EntropyCalibration2"
    # every float tensor of the FP32 graph, run on the calibration frames the report lists
    model = onnx.shape_inference.infer_shapes(onnx.load(str(folder / "model.onnx")))
    floats = [
        v.name
        for v in [*model.graph.value_info, *model.graph.input, *model.graph.output]
        if v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    ]
    del model.graph.output[:]
    model.graph.output.extend(onnx.ValueInfoProto(name=n) for n in floats)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    by_rel = {f.rel: f for f in scan_kamino(tiny_data).frames}
    listed = _step(report, "quantize")["checks"]["calibration"]["frames"]
    _, images, _ = load_frames(
        [by_rel[r] for r in listed], tuple(report["model"]["input_shape"][2:])
    )
    amax = dict.fromkeys(floats, 0.0)
    for image in images:
        outputs = session.run(floats, {"image": normalise_batch(image[None])})
        for name, value in zip(floats, outputs, strict=True):
            amax[name] = max(amax[name], float(np.abs(value).max()))
    assert set(scales) == set(floats)
    for name in floats:
        # rel 1e-5: ONNX Runtime fuses ops differently in the two sessions (last-bit rounding)
        assert scales[name] == pytest.approx(amax[name] / 127.0, rel=1e-5), name


def _islands(
    model: onnx.ModelProto, names: list[str]
) -> list[tuple[onnx.NodeProto, onnx.NodeProto]]:
    """The float convs among ``names`` that read an int8 tensor, with the DequantizeLinear
    feeding each (a conv after a float op, such as the pyramid's ReduceMean, reads no int8)."""
    producer = {o: n for n in model.graph.node for o in n.output}
    convs = [n for n in model.graph.node if n.name in names]
    return [
        (c, producer[c.input[0]])
        for c in convs
        if c.input[0] in producer and producer[c.input[0]].op_type == "DequantizeLinear"
    ]


@pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed (the [openvino] extra)")
def test_float_islands_compute_float_in_onnxruntime_and_openvino(
    runs, tiny_data: Path, tmp_path: Path
) -> None:
    import torch

    from cmsnet_export.bench import LoadedModel

    folder, report = runs["islands"]
    artefact = folder / report["artifact"]
    # (the two runtimes on a whole artefact are compared on the trained CM3 in
    # test_int8_isa.py: on this random network one-step rounding ties between them grow block
    # by block into another labelling, 57 % agreement on an AVX2 CPU, 93–99.9 % on a VNNI one)
    # each float conv kept between int8 neighbours, cut out with its int8 input and its int8
    # output (DQ → Conv → Q → DQ, the shape ONNX Runtime would fuse into a per-tensor int8
    # QLinearConv): both runtimes give the QDQ graph's float arithmetic, re-quantized
    model = onnx.load(str(artefact))
    inits = {i.name: onnx.numpy_helper.to_array(i) for i in model.graph.initializer}
    consumers = {i: n for n in model.graph.node for i in n.input}
    kept = [
        node
        for e in _step(report, "quantize")["checks"]["excluded"]
        if not e["reason"].startswith("float_head")  # the head ends the graph in float: no Q after
        for node in ([e["node"]] if "node" in e else e["nodes"])
    ]
    islands = _islands(model, kept)
    assert islands
    rng = np.random.default_rng(0)
    for conv, dq in islands:
        q_out = consumers[conv.output[0]]
        dq_out = consumers[q_out.output[0]]
        assert (q_out.op_type, dq_out.op_type) == ("QuantizeLinear", "DequantizeLinear")
        part = tmp_path / "island.onnx"
        onnx.utils.extract_model(str(artefact), str(part), [dq.input[0]], [dq_out.output[0]])
        scale, zero = inits[dq.input[1]], inits[dq.input[2]]
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in conv.attribute}
        shape = [
            d.dim_value for d in onnx.load(str(part)).graph.input[0].type.tensor_type.shape.dim
        ]
        q = rng.integers(0, 256, (1, *shape[1:])).astype(zero.dtype)
        channel = (1, -1, 1, 1) if scale.ndim else ()
        real = (q.astype(np.float64) - zero.reshape(channel)) * scale.reshape(channel)
        pads = attrs.get("pads", [0, 0, 0, 0])
        assert pads[:2] == pads[2:]
        bias = inits[conv.input[2]].astype(np.float64) if len(conv.input) > 2 else None
        y = torch.nn.functional.conv2d(
            torch.from_numpy(real),
            torch.from_numpy(inits[conv.input[1]].astype(np.float64)),
            None if bias is None else torch.from_numpy(bias),
            stride=attrs.get("strides", [1, 1]),
            padding=pads[:2],
            dilation=attrs.get("dilations", [1, 1]),
            groups=attrs.get("group", 1),
        ).numpy()
        out_scale, out_zero = inits[q_out.input[1]], inits[q_out.input[2]]
        info = np.iinfo(out_zero.dtype)
        steps = np.clip(np.rint(y / out_scale) + out_zero, info.min, info.max)
        expected = (steps - out_zero) * out_scale
        for runtime in ("onnxruntime", "openvino"):
            got = LoadedModel(part, runtime, None, 1).run(q)[0]
            off = np.abs(got - expected) > out_scale / 2
            # rounding ties aside (measured 0.003 % on CM3), every value is the QDQ graph's;
            # a per-tensor int8 conv in its place moved 5.7 % of them
            assert float(off.mean()) <= 1e-3, (conv.name, runtime, float(off.mean()))
            assert np.abs(got - expected).max() <= 1.01 * out_scale, (conv.name, runtime)


def test_verify_fails_on_an_artefact_that_no_longer_scores_its_report(
    runs, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Hashes made to match a swapped-in model: only the re-scoring can catch it."""
    import shutil

    from cmsnet_export.bench import sha256

    source, report = runs["islands"]
    folder = tmp_path / "tampered"
    shutil.copytree(source, folder)
    model = onnx.load(str(folder / report["artifact"]))
    # int32 behind a DQ where the classifier is int8, float where the preset keeps the head float
    bias = next(i for i in model.graph.initializer if i.name.startswith("model.classifier.bias"))
    values = onnx.numpy_helper.to_array(bias).copy()
    values[0] = np.iinfo(np.int32).max // 2 if values.dtype == np.int32 else 1e6  # all background
    bias.CopyFrom(onnx.numpy_helper.from_array(values, bias.name))
    onnx.save(model, str(folder / report["artifact"]))
    digest = sha256(folder / report["artifact"])
    report = {**report, "artifact_sha256": digest}
    report["files"][report["artifact"]]["sha256"] = digest
    (folder / "report.json").write_text(json.dumps(report))
    with pytest.raises(SystemExit) as exc:
        main(["verify", str(folder)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"error: {folder}: the artefact scores mIoU "), err
    assert "the report says" in err[-1]
