"""Deployment targets: the graph forms, the conformance check, refused precisions, kit and ingest.

Small arrangements at 65×97 (not a multiple of the output stride) on the generated tree and the
real Kamino frames; the board's side of a kit is stood in for by tests/fake_trtexec.py, which
writes trtexec's documented output formats with ONNX Runtime computing the network.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import yaml
from conftest import TINY_INPUT, write_recipe
from onnx import TensorProto, helper

from cmsnet_export.artefact_metadata import InputSpec, prepare_input
from cmsnet_export.bench import ort_session
from cmsnet_export.checkpoint import save_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.deploy.conformance import conformance
from cmsnet_export.deploy.ingest import ingest
from cmsnet_export.deploy.kit import make_kit
from cmsnet_export.deploy.targets import targets
from cmsnet_export.errors import CmsnetError, RecipeError
from cmsnet_export.models import build
from cmsnet_export.models.interpolation import separable_resize
from cmsnet_export.pipeline.build import build_context, run_steps
from cmsnet_export.recipe import load_recipe
from cmsnet_export.report.compare import Constraints, compare

FAKE_TRTEXEC = Path(__file__).with_name("fake_trtexec.py")
#: labels the fake board changes in each output when a test asks it to disagree
FLIPS = 50
EXPORT_ONLY = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {}\n"
REPO = Path(__file__).resolve().parents[1]


def _with_target(recipe: Path, target: str) -> Path:
    recipe.write_text(recipe.read_text().replace("steps:", f"target: {target}\nsteps:", 1))
    return recipe


def _steps(recipe: Path, workdir: Path) -> Path:
    """Run a recipe's steps only (no evaluation, no timing); the FP32 graph they exported."""
    loaded, _ = load_recipe(recipe)
    ctx = build_context(loaded, workdir, log=lambda _: None)
    done = run_steps(loaded, ctx, log=lambda _: None)
    assert ctx.float_onnx_path is not None
    (workdir / "steps.json").write_text(json.dumps(done.reports, default=str))
    return ctx.float_onnx_path


@pytest.fixture(scope="module")
def forms(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    """The FP32 graph each target's export writes for the tiny CM3."""
    root = tmp_path_factory.mktemp("forms")
    out = {}
    for name in targets():
        recipe = write_recipe(root / f"{name}.yaml", tiny_checkpoint, tiny_data, EXPORT_ONLY)
        _with_target(recipe, name)
        (root / name).mkdir()
        out[name] = _steps(recipe, root / name)
    return out


def _kamino_inputs(kamino_root: Path, size: tuple[int, int] = TINY_INPUT) -> np.ndarray:
    frames = scan_kamino(kamino_root).frames
    _, images, _ = load_frames(frames, size)
    return prepare_input(images, InputSpec.of("float_nchw"))


def _run(path: Path, x: np.ndarray) -> np.ndarray:
    session = ort_session(path, threads=1)
    name = session.get_inputs()[0].name
    return np.concatenate([session.run(None, {name: x[i : i + 1]})[0] for i in range(len(x))])


def test_every_target_form_gives_the_opset17_labels(
    forms: dict[str, Path], kamino_root: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """Each target's FP32 graph, on the real Kamino frames in ONNX Runtime, labels every pixel as
    the opset-17 standard export does; the legacy one is opset 9 with no Resize, static batch,
    and its export step measured it against the opset-17 export (max |Δlogit| reported)."""
    x = _kamino_inputs(kamino_root)
    reference = _run(forms["onnxruntime-cpu"], x)
    for name, path in forms.items():
        assert np.array_equal(_run(path, x), reference), name
        model = onnx.load(str(path))
        ops = {n.op_type for n in model.graph.node}
        opset = next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
        assert opset == targets()[name].opset, name
        if targets()[name].graph_form == "legacy":
            assert "Resize" not in ops and "Expand" not in ops and "Upsample" not in ops
            assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_value == 1
            steps = json.loads((path.parent / "steps.json").read_text())
            proof = next(s for s in steps if s["name"] == "export")["checks"]["legacy_form"]
            # the export step's record, recomputed here from the two written graphs on the frames
            # the proof names: the logits their ArgMax reads, and the labels they give
            by_rel = {f.rel: f for f in scan_kamino(tiny_data).frames}
            _, images, _ = load_frames([by_rel[r] for r in proof["frames"]], TINY_INPUT)
            shown = prepare_input(images, InputSpec.of("float_nchw"))
            legacy = _run(_logits_graph(path, tmp_path / f"{name}.onnx"), shown)
            standard = _run(_logits_graph(forms["onnxruntime-cpu"], tmp_path / "std.onnx"), shown)
            ours = float(np.abs(legacy - standard).max())
            assert len(proof["frames"]) >= 2 and 0 < ours < 1e-4
            assert proof["max_abs_logit_diff"] == pytest.approx(ours, rel=1e-2, abs=1e-7)
            same = float((legacy.argmax(axis=1) == standard.argmax(axis=1)).mean())
            assert proof["logit_labels_identical"] == same == 1.0
            same = float((_run(path, shown) == standard.argmax(axis=1)).mean())
            assert proof["artefact_labels_identical"] == same == 1.0
        else:
            assert "Resize" in ops


def _logits_graph(path: Path, out: Path) -> Path:
    """``out``: the graph with what its ArgMax reads (the full-size logits) as its output."""
    model = onnx.load(str(path))
    argmax = next(n for n in model.graph.node if n.op_type == "ArgMax")
    del model.graph.output[:]
    model.graph.output.extend([onnx.ValueInfoProto(name=argmax.input[0])])
    onnx.save(model, str(out))
    return out


@pytest.mark.parametrize("name", ["CM4", "CM7"])
def test_separable_resize_is_exact_for_pooled_branches_and_the_shortcut(
    name: str, kamino_root: Path, tmp_path: Path
) -> None:
    """SPP's 2×2 and 3×3 pools back to 4×7 and the shortcut's ×2 (CM7: both), written as
    Transpose + constant 1×1 Conv at opset 9: the same logits as the Resize graph within float
    rounding, the same labels, on real frames."""
    torch.manual_seed(0)
    model = build(name, input_size=TINY_INPUT).eval()
    model.output = "logits"
    x = _kamino_inputs(kamino_root)
    logits = {}
    for legacy, opset in ((False, 17), (True, 9)):
        path = tmp_path / f"{legacy}.onnx"
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            context = separable_resize() if legacy else warnings.catch_warnings()
            with context:
                torch.onnx.export(
                    model,
                    (torch.zeros(1, 3, *TINY_INPUT),),
                    str(path),
                    opset_version=opset,
                    input_names=["image"],
                    output_names=["logits"],
                    dynamo=False,
                )
        ops = {n.op_type for n in onnx.load(str(path)).graph.node}
        assert ("Resize" in ops) != legacy
        logits[legacy] = _run(path, x)
    print(f"{name}: max |Δlogit| {np.abs(logits[True] - logits[False]).max():.3g}")
    assert np.abs(logits[True] - logits[False]).max() < 1e-4
    assert np.array_equal(logits[True].argmax(axis=1), logits[False].argmax(axis=1))


def test_conformance_of_each_form(forms: dict[str, Path]) -> None:
    """The legacy form imports in TensorRT 5.0 and 5.1; the standard opset-17 graph does not, and
    each Resize and each Clip with input bounds is named; it imports in 8.6 and 10."""
    for name in ("drive-px2-dgpu", "drive-px2-igpu"):
        result = conformance(forms[name], name)
        assert result["passed"], result
        assert [g["generation"] for g in result["generations"]] == [
            "onnx-tensorrt-5.0",
            "onnx-tensorrt-5.1",
        ]
    standard = forms["onnxruntime-cpu"]
    refused = conformance(standard, "drive-px2-dgpu")
    assert not refused["passed"]
    problems = {(f["node"], f["op"]) for g in refused["generations"] for f in g["findings"]}
    model = onnx.load(str(standard))
    for node in model.graph.node:
        if node.op_type in ("Resize", "Clip"):
            assert (node.name, node.op_type) in problems, node.name
    assert ("(graph)", "opset") in problems
    for name in ("tensorrt-8.6", "tensorrt-10", "onnxruntime-cpu"):
        assert conformance(standard, name)["passed"], name
    try:
        import openvino  # noqa: F401
    except ImportError:
        return
    assert conformance(forms["openvino-cpu"], "openvino-cpu")["passed"]


def _graph(
    nodes: list[onnx.NodeProto],
    inits: list[onnx.TensorProto] = (),  # type: ignore[assignment]
    opset: int = 9,
    in_type: int = TensorProto.FLOAT,
    out: str = "y",
    out_type: int = TensorProto.FLOAT,
) -> onnx.ModelProto:
    x = helper.make_tensor_value_info("x", in_type, [1, 4, 6, 8])
    y = helper.make_tensor_value_info(out, out_type, None)
    graph = helper.make_graph(nodes, "g", [x], [y], initializer=list(inits))
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])


def _const(
    name: str, values: list[float] | np.ndarray, dtype: type = np.float32
) -> onnx.TensorProto:
    return onnx.numpy_helper.from_array(np.asarray(values, dtype=dtype), name)


UNSUPPORTED = {
    "resize": (
        _graph(
            [helper.make_node("Resize", ["x", "", "s"], ["y"], name="the_resize", mode="linear")],
            [_const("s", [1, 1, 2, 2])],
            opset=11,
        ),
        "the_resize",
        "Resize",
    ),
    "expand": (
        _graph(
            [helper.make_node("Expand", ["x", "shape"], ["y"], name="the_expand")],
            [_const("shape", [1, 4, 6, 8], np.int64)],
            opset=9,
        ),
        "the_expand",
        "no importer",
    ),
    "clip_inputs": (
        _graph(
            [helper.make_node("Clip", ["x", "lo", "hi"], ["y"], name="relu6")],
            [_const("lo", 0.0), _const("hi", 6.0)],
            opset=11,
        ),
        "relu6",
        "reads the attributes only",
    ),
    "pad_input": (
        _graph(
            [helper.make_node("Pad", ["x", "pads"], ["y"], name="the_pad")],
            [_const("pads", [0, 0, 1, 1, 0, 0, 1, 1], np.int64)],
            opset=11,
        ),
        "the_pad",
        "pads given as an input",
    ),
    "pad_reflect": (
        _graph(
            [
                helper.make_node(
                    "Pad",
                    ["x"],
                    ["y"],
                    name="reflected",
                    mode="reflect",
                    pads=[0, 0, 1, 1, 0, 0, 1, 1],
                )
            ],
        ),
        "reflected",
        "zero-constant padding only",
    ),
    "quantize_linear": (
        _graph(
            [helper.make_node("QuantizeLinear", ["x", "sc", "zp"], ["y"], name="q")],
            [_const("sc", 0.1), _const("zp", 0, np.int8)],
            opset=10,
            out_type=TensorProto.INT8,
        ),
        "q",
        "QuantizeLinear",
    ),
    "cast_to_int32": (
        _graph(
            [helper.make_node("Cast", ["x"], ["y"], name="to_int", to=TensorProto.INT32)],
            out_type=TensorProto.INT32,
        ),
        "to_int",
        "Cast FLOAT → INT32",
    ),
    "argmax_over_batch": (
        _graph(
            [helper.make_node("ArgMax", ["x"], ["y"], name="over_batch", axis=0, keepdims=0)],
            out_type=TensorProto.INT64,
        ),
        "over_batch",
        "batch axis",
    ),
    "transpose_batch": (
        _graph([helper.make_node("Transpose", ["x"], ["y"], name="swap", perm=[1, 0, 2, 3])]),
        "swap",
        "moves the batch axis",
    ),
    "matmul_constant": (
        _graph(
            [helper.make_node("MatMul", ["x", "w"], ["y"], name="interp")],
            [_const("w", np.ones((8, 5)))],
        ),
        "interp",
        "FullyConnected",
    ),
    "upsample_linear": (
        _graph(
            [helper.make_node("Upsample", ["x", "s"], ["y"], name="bilinear", mode="linear")],
            [_const("s", [1, 1, 2, 2])],
        ),
        "bilinear",
        "nearest only",
    ),
    "uint8_input": (
        _graph(
            [helper.make_node("Cast", ["x"], ["y"], name="normalise", to=TensorProto.FLOAT)],
            in_type=TensorProto.UINT8,
        ),
        "x",
        "input dtype UINT8",
    ),
}


@pytest.mark.parametrize("kind", sorted(UNSUPPORTED))
def test_conformance_refuses_each_unsupported_kind_and_names_the_node(
    kind: str, tmp_path: Path
) -> None:
    model, node, words = UNSUPPORTED[kind]
    path = tmp_path / f"{kind}.onnx"
    onnx.save(model, str(path))
    result = conformance(path, "drive-px2-dgpu")
    assert not result["passed"]
    findings = [f for g in result["generations"] for f in g["findings"]]
    named = [f for f in findings if f["node"] == node]
    assert named, findings
    assert any(words in f["problem"] or words in f["op"] for f in named), named
    assert all(f["source"] for f in findings)  # every rule says where it is written


def _save_unsupported(kind: str, path: Path) -> str:
    """Write UNSUPPORTED's ``kind`` graph at ``path``; the node TensorRT 5 would not import."""
    model, node, _ = UNSUPPORTED[kind]
    onnx.save(model, str(path))
    return node


def test_check_target_cli_names_the_node(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "clip.onnx"
    node = _save_unsupported("clip_inputs", path)
    with pytest.raises(SystemExit) as exc:
        main(["check", str(path), "--target", "drive-px2-igpu"])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "would not import" in err and node in err and "builtin_op_importers.cpp" in err
    with pytest.raises(SystemExit) as exc:
        main(["check", str(path), "--target", "jetson-nano"])
    assert exc.value.code == 2
    assert "unknown target 'jetson-nano'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("target", "steps", "message"),
    [
        (
            "drive-px2-dgpu",
            EXPORT_ONLY + "  - fp16: {}\n",
            "target: drive-px2-dgpu cannot run fp16 fast: the GP106 (compute capability 6.1) "
            "runs FP16 at 1/64",
        ),
        (
            "drive-px2-igpu",
            EXPORT_ONLY + "  - quantize: {calibration: {frames: 2}}\n",
            "target: drive-px2-igpu cannot run int8 fast: the Parker GP10B",
        ),
        (
            "onnxruntime-cpu",
            EXPORT_ONLY + "  - fp16: {}\n",
            "target: onnxruntime-cpu cannot run fp16 fast",
        ),
        (
            "drive-px2-dgpu",
            EXPORT_ONLY.replace("export: {}", "export: {opset: 17}"),
            "steps.2.export.opset: 17 contradicts target drive-px2-dgpu, which needs 9",
        ),
        (
            "onnxruntime-cpu",
            EXPORT_ONLY + "  - quantize: {target: tensorrt}\n",
            "steps.3.quantize.target: 'tensorrt' contradicts target onnxruntime-cpu",
        ),
        (
            "drive-px2-dgpu",
            EXPORT_ONLY + "  - quantize: {accuracy: {max_miou_drop: 0.3}}\n",
            "steps.3.quantize.accuracy: target drive-px2-dgpu builds INT8 implicitly",
        ),
        ("px2", EXPORT_ONLY, "target: unknown target 'px2'"),
    ],
)
def test_refused_precision_or_setting_is_one_line(
    target: str,
    steps: str,
    message: str,
    tiny_checkpoint: Path,
    tiny_data: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    recipe = write_recipe(tmp_path / "r.yaml", tiny_checkpoint, tiny_data, steps)
    _with_target(recipe, target)
    with pytest.raises(RecipeError, match="^" + str(recipe).replace(".", r"\.")):
        load_recipe(recipe)
    with pytest.raises(SystemExit) as exc:
        main([str(recipe), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {recipe}: ")
    assert message in err
    assert not (tmp_path / "out").exists()


def _one_error_line(err: str) -> str:
    """The CLI's error line, checked to be the only one."""
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err
    return errors[0]


def test_a_recipe_whose_file_would_not_import_publishes_nothing(
    tiny_checkpoint: Path,
    tiny_data: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The run's own conformance gate (docs/targets.md: a run fails, nothing published, if its
    file would not import), with the check the pipeline calls made to find a Clip TensorRT 5
    cannot import: exit 2, one line naming the file, and no output folder, whole or half."""
    clip = tmp_path / "clip.onnx"
    node = _save_unsupported("clip_inputs", clip)
    checked: list[str] = []

    def failing(path: Path, target: object) -> dict[str, object]:
        checked.append(Path(path).name)
        return conformance(clip, "drive-px2-dgpu")

    monkeypatch.setattr("cmsnet_export.pipeline.facts.conformance", failing)
    recipe = write_recipe(tmp_path / "r.yaml", tiny_checkpoint, tiny_data, EXPORT_ONLY)
    _with_target(recipe, "tensorrt-8.6")
    with pytest.raises(SystemExit) as exc:
        main([str(recipe), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2 and checked == ["model.onnx"]
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"error: {recipe}: model.onnx would not import on target ")
    assert node in line
    assert not (tmp_path / "out").exists()


# --- kit → run.sh (fake trtexec) → ingest → compare -----------------------------------------------


@pytest.fixture(scope="module")
def px2_runs(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    """The tiny CM3 built for the PX2's dGPU (INT8, implicit) and for TensorRT 8.6 (FP32)."""
    root = tmp_path_factory.mktemp("px2")
    out = {}
    for name, target, extra in (
        ("dgpu", "drive-px2-dgpu", "  - quantize: {calibration: {frames: 2, split: train}}\n"),
        ("trt", "tensorrt-8.6", ""),
    ):
        recipe = write_recipe(
            root / f"{name}.yaml", tiny_checkpoint, tiny_data, EXPORT_ONLY + extra
        )
        _with_target(recipe, target)
        main([str(recipe), "--out", str(root)])
        out[name] = root / name
    return out


def _run_sh(kit: Path, generation: str, **env: str) -> None:
    environ = {
        **os.environ,
        "TRTEXEC": str(FAKE_TRTEXEC),
        "FAKE_TRTEXEC_GENERATION": generation,
        "TRT_VERSION": "5.1.5" if generation == "5" else "8.6.1",
        "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
        **env,
    }
    subprocess.run(
        ["bash", str(kit / "run.sh")], check=True, env=environ, capture_output=True, timeout=120
    )


def test_tensorrt5_kit_round_trip(
    px2_runs: dict[str, Path], tiny_data: Path, tmp_path: Path
) -> None:
    """The dGPU kit: the FP32 legacy graph + the cache under the requested version's header,
    run.sh with TensorRT 5's flags only, the cache handed to trtexec as it is (the board runs
    the kit's version); ingest reads trtexec 5's log lines, and run_engine.py's raw outputs
    when they exist."""
    kit = tmp_path / "kit"
    manifest = make_kit(
        px2_runs["dgpu"], kit, tensorrt_version="5.1.5", frames=2, iterations=20, via="trtexec"
    )
    assert manifest["deployed"]["file"] == "model.onnx"
    # the report's conformance check names the board's file as published, beside report.json
    checked = json.loads((px2_runs["dgpu"] / "report.json").read_text())["target"]["conformance"]
    assert checked["artifact"] == "model.onnx" and checked["passed"]
    assert (kit / "calibration.cache").read_text().startswith("TRT-5105-EntropyCalibration2\n")
    assert manifest["flags"] == ["--int8"]
    assert {p.name for p in (kit / "inputs").iterdir()} == {"frame_000.raw", "frame_001.raw"}
    x = np.fromfile(kit / "inputs" / "frame_000.raw", dtype=np.float32)
    assert x.size == 3 * TINY_INPUT[0] * TINY_INPUT[1] and -1.0 <= x.min() <= x.max() <= 1.0
    _run_sh(kit, "5")  # fake trtexec refuses any flag TensorRT 5.1's trtexec.cpp does not parse
    assert "--calib=calibration.cache" in (kit / "results" / "command.txt").read_text()
    assert not (kit / "results" / "calibration.cache").exists()  # no header rewritten
    record, path = ingest(kit)
    assert path == kit / "bench.drive-px2-dgpu.json"
    assert record["labels"] is None  # no TensorRT Python bindings here: timings only
    assert record["iterations"] == 20 and record["latency"]["1"]["fps"] > 0
    assert (
        record["artifact_sha256"]
        == json.loads((px2_runs["dgpu"] / "report.json").read_text())["artifact_sha256"]
    )
    # what run_engine.py writes on a board with the bindings: raw INT32 labels per frame, here
    # the FP32 graph's (what the board builds from) as ONNX Runtime gives them on the frames,
    # computed here, not the kit's own expected files; and the INT8 stand-in's the same way
    by_rel = {f.rel: f for f in scan_kamino(tiny_data).frames}
    _, images, _ = load_frames([by_rel[f["rel"]] for f in manifest["frames"]], TINY_INPUT)
    x = prepare_input(images, InputSpec.of("float_nchw"))
    fp32 = _run(px2_runs["dgpu"] / "model.onnx", x).reshape(len(x), *TINY_INPUT)
    int8 = _run(px2_runs["dgpu"] / "model.int8.onnx", x).reshape(len(x), *TINY_INPUT)
    described = []
    for frame, labels in zip(manifest["frames"], fp32.astype(np.int32), strict=True):
        labels.tofile(kit / "results" / f"{frame['name']}.output.raw")
        described.append(
            {
                "frame": frame["name"],
                "file": f"results/{frame['name']}.output.raw",
                "dtype": "int32",
                "shape": list(TINY_INPUT),
            }
        )
    (kit / "results" / "outputs.json").write_text(json.dumps(described))
    record, _ = ingest(kit)
    assert record["labels"]["agreement_fp32"] == 1.0  # the kit's FP32 labels are ONNX Runtime's
    # against the INT8 stand-in's labels: the share computed here
    assert record["labels"]["agreement"] == pytest.approx(float((fp32 == int8).mean()), abs=1e-12)


def test_tensorrt86_kit_round_trip_and_compare(
    px2_runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A TensorRT 8.6 kit: run.sh with --loadInputs/--exportTimes/--exportOutput; ingest reads
    their JSON, the labels agree, and compare ranks the artefact by the board's FPS."""
    kit = tmp_path / "kit"
    main(["kit", str(px2_runs["trt"]), "--out", str(kit), "--frames", "3", "--iterations", "30"])
    assert "run.sh" in capsys.readouterr().err
    _run_sh(kit, "8.6")
    main(["ingest", str(kit)])
    record = json.loads((kit / "bench.tensorrt-8.6.json").read_text())
    assert record["labels"]["agreement"] == 1.0 and len(record["labels"]["frames"]) == 3
    assert record["device"]["tensorrt"] == "8.6.1" and record["iterations"] == 30
    fps = record["latency"]["1"]["fps"]
    result = compare([px2_runs["trt"], kit / "bench.tensorrt-8.6.json"], Constraints(min_fps=20))
    (row,) = result["rows"]
    assert row["fps_1"] == pytest.approx(fps) and "tensorrt-8.6" in row["measured_on"]
    assert result["decision"]["best"] == "trt"
    # a board that labels some pixels otherwise: fake_trtexec turns the first FLIPS labels of
    # each output into (label + 1) mod 10, never the label itself, so FLIPS of each frame's
    # 65 × 97 pixels disagree, on every frame and overall
    _run_sh(kit, "8.6", FAKE_TRTEXEC_FLIP=str(FLIPS))
    flipped, _ = ingest(kit, tmp_path / "flipped.json")
    share = 1 - FLIPS / (TINY_INPUT[0] * TINY_INPUT[1])
    labels = flipped["labels"]
    assert labels["agreement"] == pytest.approx(share, abs=1e-12)
    assert labels["min_frame_agreement"] == pytest.approx(share, abs=1e-12)
    assert [f["agreement"] for f in labels["frames"]] == pytest.approx([share] * 3, abs=1e-12)


def _with_an_expand(path: Path) -> str:
    """The network at ``path`` with an identity Expand (opset 9; onnx-tensorrt 5 has no importer
    for it) on its input, the file otherwise as written (its metadata included); the node."""
    model = onnx.load(str(path))
    source, expanded = model.graph.input[0].name, "expanded_input"
    for node in model.graph.node:
        node.input[:] = [expanded if name == source else name for name in node.input]
    model.graph.initializer.append(_const("ones", [1, 1, 1, 1], np.int64))
    model.graph.node.insert(
        0, helper.make_node("Expand", [source, "ones"], [expanded], name="the_expand")
    )
    onnx.save(model, str(path))
    return "the_expand"


def test_kit_refuses_a_board_file_that_would_not_import(
    px2_runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """make_kit's own conformance gate: the dGPU folder with the file the board builds from
    (model.onnx) given a node TensorRT 5 cannot import, and its sha256 in report.json updated so
    that only the gate can refuse it: one line naming the file, and no kit folder."""
    folder = Path(shutil.copytree(px2_runs["dgpu"], tmp_path / "dgpu"))
    node = _with_an_expand(folder / "model.onnx")
    assert not conformance(folder / "model.onnx", "drive-px2-dgpu")["passed"]
    report = json.loads((folder / "report.json").read_text())
    assert report["artifact"] != "model.onnx"  # the INT8 stand-in: its sha256 is unchanged
    digest = hashlib.sha256((folder / "model.onnx").read_bytes()).hexdigest()
    report["files"]["model.onnx"]["sha256"] = digest
    (folder / "report.json").write_text(json.dumps(report))
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["kit", str(folder), "--out", str(tmp_path / "kit"), "--via", "trtexec"])
    assert exc.value.code == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "model.onnx would not import on target drive-px2-dgpu" in line and node in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dgpu"]  # no kit, no temporary one


def test_ingest_of_an_unfinished_run_is_one_clear_error(
    px2_runs: dict[str, Path], tmp_path: Path
) -> None:
    kit = tmp_path / "kit"
    make_kit(px2_runs["trt"], kit, frames=1, iterations=5)
    with pytest.raises(CmsnetError, match=r"board\.txt is missing"):
        ingest(kit)
    with pytest.raises(CmsnetError, match="not empty"):
        make_kit(px2_runs["trt"], kit)
    with pytest.raises(CmsnetError, match="cannot run int8 fast"):
        make_kit(px2_runs["dgpu"], tmp_path / "igpu", target="drive-px2-igpu")
    assert not (tmp_path / "igpu").exists()


# --- every shipped recipe, for its target -----------------------------------------------------


@pytest.fixture(scope="module")
def cm0_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    model = build("CM0", input_size=TINY_INPUT, padding="symmetric", dilation="deeplab")
    return save_checkpoint(model, tmp_path_factory.mktemp("cm0") / "cm0.safetensors")


@pytest.mark.parametrize("path", sorted((REPO / "recipes").glob("*.yaml")), ids=lambda p: p.stem)
def test_shipped_recipe_conforms_to_its_target(
    path: Path, tiny_checkpoint: Path, cm0_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """The recipe's own steps and target on a small network of its arrangement (the slow steps
    trimmed: no fine-tune, 2 calibration frames, no accuracy budget): the file its target
    deploys passes that target's conformance check."""
    raw = yaml.safe_load(path.read_text())
    assert raw.get("target") in targets(), "every shipped recipe names its target"
    arrangement = raw["model"].get("arrangement", "CM3")
    raw["model"] = {"checkpoint": str(cm0_checkpoint if arrangement == "CM0" else tiny_checkpoint)}
    raw["data"] = {"root": str(tiny_data), "eval_split": "test", "eval_frames": 2}
    steps = []
    for step in raw["steps"]:
        ((name, body),) = step.items()
        if name == "finetune":
            continue
        if name == "output_stride":
            body = {k: v for k, v in body.items() if k != "finetune"}
        if name == "prune" and "macs" in body:  # one ratio instead of the search
            body = {k: v for k, v in body.items() if k not in ("macs", "search")} | {"ratio": 0.5}
        if name == "prune" and "reconstruct" in body:  # the refit kept: it adds conv biases
            body["reconstruct"] = {"frames": 4, "held_out": 2, "positions": 256}
        if name == "quantize":
            body = {k: v for k, v in body.items() if k not in ("accuracy", "bias_correction")}
            body["calibration"] = {**body.get("calibration", {}), "frames": 2}
        steps.append({name: body})
    raw["steps"] = steps
    small = tmp_path / path.name
    small.write_text(yaml.safe_dump(raw))
    loaded, _ = load_recipe(small)
    (tmp_path / "work").mkdir()
    ctx = build_context(loaded, tmp_path / "work", log=lambda _: None)
    run_steps(loaded, ctx, log=lambda _: None)
    target = targets()[raw["target"]]
    assert ctx.onnx_path is not None
    float_name = ctx.float_onnx_path.name if ctx.float_onnx_path else None
    deployed = target.deployed_name(ctx.precision, ctx.onnx_path.name, float_name)  # type: ignore[arg-type]
    result = conformance(ctx.workdir / deployed, target)
    assert result["passed"], result
