"""Hand-off to deployment: the artefact describes itself, predict on own frames/videos, example."""

from __future__ import annotations

import json
import site
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from conftest import REPO, write_recipe

from cmsnet_export.artefact_metadata import InputSpec, input_size, read_metadata
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, normalise_batch, scan_kamino
from cmsnet_export.data.labelme import CLASSES
from cmsnet_export.render import PALETTE, colourise
from cmsnet_export.runtimes import OrtPredictor

BASE = """  - remove: {softmax: argmax, dropout: true}
  - fuse_bn: {}
"""
KINDS = {
    "fp32": ("  - export: {opset: 17}\n", "model.onnx"),
    "uint8": ("  - export: {opset: 17, input: uint8_nhwc, labels: uint8}\n", "model.onnx"),
    "int8": (
        "  - export: {opset: 17}\n  - quantize: {calibration: {frames: 2, split: train}}\n",
        "model.int8.onnx",
    ),
    "tensorrt": (
        "  - export: {opset: 17}\n"
        "  - quantize: {calibration: {frames: 2, split: train}, target: tensorrt}\n",
        "model.int8.onnx",
    ),
    "fp16": ("  - export: {opset: 17}\n  - fp16: {}\n", "model.fp16.onnx"),
}


@pytest.fixture(scope="module")
def built(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("handoff")
    out = {}
    for kind, (steps, name) in KINDS.items():
        recipe = write_recipe(tmp / f"{kind}.yaml", tiny_checkpoint, tiny_data, BASE + steps)
        main([str(recipe), "--out", str(tmp)])
        out[kind] = tmp / kind / name
    return out


def test_metadata_round_trip_every_recipe_kind(built: dict[str, Path], tiny_checkpoint: Path):
    from cmsnet_export.bench import sha256

    expected = {
        "fp32": ("fp32", None, "float32", "NCHW"),
        "uint8": ("fp32", None, "uint8", "NHWC"),
        "int8": ("int8", "onnxruntime", "float32", "NCHW"),
        "tensorrt": ("int8", "tensorrt", "float32", "NCHW"),
        "fp16": ("fp16", None, "float32", "NCHW"),
    }
    for kind, path in built.items():
        meta = read_metadata(path)
        assert meta is not None, kind
        precision, target, dtype, layout = expected[kind]
        assert (meta.precision, meta.target, meta.input.dtype, meta.input.layout) == (
            precision,
            target,
            dtype,
            layout,
        ), kind
        assert meta.input.normalisation == ("in the graph" if kind == "uint8" else "x / 127.5 - 1")
        assert (meta.input.height, meta.input.width) == (65, 97)
        assert meta.arrangement == "CM3" and meta.class_names == list(CLASSES)
        assert meta.classes[1].colour == tuple(PALETTE[1])
        assert meta.output.kind == "labels" and meta.output.stride == 1
        assert meta.output.dtype == ("uint8" if kind == "uint8" else "int64")
        assert meta.recipe is not None and meta.recipe.name == kind
        assert meta.checkpoint is not None and meta.checkpoint.sha256 == sha256(tiny_checkpoint)
        if precision == "int8":
            assert meta.calibration is not None
            assert (meta.calibration.frames, meta.calibration.split) == (2, "train")
        else:
            assert meta.calibration is None
        # only our entries: no onnxsim removed-node lists, no quantizer bookkeeping
        keys = [p.key for p in onnx.load(str(path), load_external_data=False).metadata_props]
        assert keys and all(k.startswith("cmsnet.") for k in keys), keys
        report = json.loads((path.parent / "report.json").read_text())
        assert report["files"][path.name]["sha256"] == sha256(path)  # hashed after stamping


def test_describe(built: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    main(["describe", str(built["int8"]), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["metadata"]["precision"] == "int8"
    # each conv as the written graph has it: int8 where its data and its weights come through
    # a DequantizeLinear, else a float island; the onnxruntime preset keeps the stem in float
    graph = onnx.load(str(built["int8"]))
    writer = {o: n.op_type for n in graph.graph.node for o in n.output}
    expected = {
        n.name: "int8"
        if all(writer.get(n.input[i]) == "DequantizeLinear" for i in (0, 1))
        else "float island"
        for n in graph.graph.node
        if n.op_type == "Conv"
    }
    assert result["convs"] == expected
    islands = [name for name, kind in expected.items() if kind == "float island"]
    assert islands and all("stem" in name or "classifier" in name for name in islands), islands
    assert result["conv_precision"] == {
        kind: list(expected.values()).count(kind) for kind in set(expected.values())
    }
    assert result["macs"] > 0 and result["bytes"] == built["int8"].stat().st_size
    main(["describe", str(built["fp16"]), "--json"])
    fp16 = json.loads(capsys.readouterr().out)
    assert set(fp16["conv_precision"]) == {"fp16"}
    main(["describe", str(built["uint8"])])
    text = capsys.readouterr().err  # the console writes to stderr
    assert "uint8 NHWC RGB 65×97, normalisation: in the graph" in text


def _bare(path: Path, out: Path) -> Path:
    model = onnx.load(str(path))
    del model.metadata_props[:]
    onnx.save(model, str(out))
    return out


def test_onnx_without_metadata_names_the_options(
    built: dict[str, Path], tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bare = _bare(built["uint8"], tmp_path / "bare.onnx")
    for command in (
        ["eval", str(bare), "--data", str(tiny_data)],
        ["check", str(bare), "--data", str(tiny_data), "--frames", "1"],
        ["predict", str(bare), str(tiny_data), "--out", str(tmp_path / "p")],
    ):
        with pytest.raises(SystemExit) as exc:
            main(command)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert f"error: {bare}: the ONNX file carries no cmsnet-export metadata" in err
        assert "--input-format" in err and "Traceback" not in err
    # with the options it runs, and gives what the artefact with metadata gives
    main(["eval", str(bare), "--data", str(tiny_data), "--json", "--input-format", "uint8_nhwc"])
    with_options = json.loads(capsys.readouterr().out)
    main(["eval", str(built["uint8"]), "--data", str(tiny_data), "--json"])
    assert json.loads(capsys.readouterr().out)["miou"] == with_options["miou"]


def test_predict_on_real_kamino_frames(
    built: dict[str, Path], kamino_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pred"
    main(["predict", str(built["int8"]), str(kamino_root), "--out", str(out), "--overlay"])
    frames = scan_kamino(kamino_root).frames
    summary = json.loads((out / "predict.json").read_text())
    assert summary["frames"] == len(frames) and not summary["failed"]
    first = frames[0]
    rel = first.path.relative_to(kamino_root).with_suffix("")
    labels_png = cv2.cvtColor(cv2.imread(str(out / f"{rel}.labels.png")), cv2.COLOR_BGR2RGB)
    overlay_png = cv2.imread(str(out / f"{rel}.overlay.png"))
    _, images, _ = load_frames([first], None)
    assert labels_png.shape[:2] == overlay_png.shape[:2] == images.shape[1:3]  # source size
    # the label PNG is the package's predictor at the model size, upsampled to the frame
    small = cv2.resize(images[0], (97, 65), interpolation=cv2.INTER_AREA)
    ours = OrtPredictor(built["int8"], threads=1)(small[None])[0]
    h, w = images.shape[1:3]
    expected = cv2.resize(ours.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    assert np.array_equal(labels_png, colourise(expected))


def test_predict_folder_with_a_broken_image(
    built: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(folder / f"ok{i}.png"), rng.integers(0, 255, (90, 140, 3), dtype=np.uint8))
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    out = tmp_path / "pred"
    with pytest.raises(SystemExit) as exc:
        main(["predict", str(built["fp32"]), str(folder), "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"warning: {folder / 'broken.jpg'}: cannot be read as an image" in err
    assert "1 input(s) could not be read" in err
    assert sorted(p.name for p in out.glob("*.png")) == ["ok0.labels.png", "ok1.labels.png"]
    assert not list(out.glob(".*"))  # nothing half-written


def test_predict_video_and_compare(
    built: dict[str, Path], kamino_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frames = scan_kamino(kamino_root).frames[:3]
    _, images, _ = load_frames(frames, (120, 192))
    video = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 12.0, (192, 120))
    for image in [*images, *images]:
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    writer.release()
    out = tmp_path / "pred"
    args = ["predict", str(built["int8"]), str(video), "--out", str(out), "--video"]
    main([*args, "--compare", str(built["fp32"])])
    result = cv2.VideoCapture(str(out / "drive.overlay.mp4"))
    assert result.get(cv2.CAP_PROP_FPS) == pytest.approx(12.0)
    count, first = 0, None
    while True:
        ok, frame = result.read()
        if not ok:
            break
        first = frame if first is None else first
        count += 1
    assert (
        count == 2 * len(images) and first is not None and first.shape[:2] == (120, 3 * 192)
    )  # A | B | diff
    summary = json.loads((out / "predict.json").read_text())
    assert summary["frames"] == 2 * len(images)
    # the agreement, against a copy of the FP32 graph that labels about half the pixels
    # otherwise (the two artefacts here agree on every one), computed here: the video decoded,
    # each frame at the model size (area averaging), both in ONNX Runtime, the labels back at
    # the frame's size
    decoded = []
    capture = cv2.VideoCapture(str(video))
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        decoded.append(
            normalise_batch(cv2.resize(rgb, (97, 65), interpolation=cv2.INTER_AREA)[None])
        )
    capture.release()
    other = _relabelled(built["fp32"], tmp_path / "other.onnx", decoded)
    main([*args[:4], str(tmp_path / "pred2"), "--video", "--compare", str(other)])
    shares = []
    sessions = [
        ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
        for p in (built["int8"], other)
    ]
    for x in decoded:
        a, b = (s.run(None, {"image": x})[0][0].astype(np.uint8) for s in sessions)
        a, b = (cv2.resize(v, (192, 120), interpolation=cv2.INTER_NEAREST) for v in (a, b))
        shares.append(float((a == b).mean()))
    assert len(shares) == 2 * len(images) and 0.05 < float(np.mean(shares)) < 0.95
    agreement = json.loads((tmp_path / "pred2" / "predict.json").read_text())["agreement"]
    assert agreement["drive"] == pytest.approx(float(np.mean(shares)), abs=1e-12)


def _relabelled(path: Path, out: Path, inputs: list[np.ndarray]) -> Path:
    """``path`` with one class's classifier bias raised by its median margin to the winning
    class on ``inputs``: an artefact whose labels differ from the original's on about half the
    pixels (the bilinear upsample carries a constant shift through)."""
    model = onnx.load(str(path))
    argmax = next(n for n in model.graph.node if n.op_type == "ArgMax")
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    del probe.graph.output[:]
    probe.graph.output.extend([onnx.ValueInfoProto(name=argmax.input[0])])
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    logits = np.concatenate([session.run(None, {"image": x})[0] for x in inputs])
    top = logits.max(axis=1)
    common = np.bincount(logits.argmax(axis=1).ravel()).argmax()
    margins = {
        c: float(np.median(top - logits[:, c])) for c in range(logits.shape[1]) if c != common
    }
    chosen = min(margins, key=lambda c: margins[c])
    conv = next(n for n in model.graph.node if n.name == "/model/classifier/Conv")
    bias = next(i for i in model.graph.initializer if i.name == conv.input[2])
    values = onnx.numpy_helper.to_array(bias).copy()
    values[chosen] += margins[chosen]
    bias.CopyFrom(onnx.numpy_helper.from_array(values, bias.name))
    onnx.save(model, str(out))
    return out


def test_example_script_without_the_package(
    built: dict[str, Path], kamino_root: Path, tmp_path: Path
) -> None:
    """examples/deploy_onnxruntime.py in a Python where cmsnet_export cannot be imported."""
    script = REPO / "examples" / "deploy_onnxruntime.py"
    # isolated (-I: no PYTHONPATH, no user site, not the cwd) and without site's .pth files (-S),
    # which is where the editable install of cmsnet_export lives; numpy, onnxruntime and OpenCV
    # come from the site-packages folders themselves
    boot = (
        f"import sys, runpy; sys.path += {site.getsitepackages()!r}; "
        "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
    )

    def isolated(*args: str) -> subprocess.CompletedProcess[str]:
        command = [sys.executable, "-I", "-S", "-c", boot, *args]
        return subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=60)

    (tmp_path / "probe.py").write_text("import cmsnet_export\n")
    probe = isolated(str(tmp_path / "probe.py"))
    assert probe.returncode != 0 and "No module named 'cmsnet_export'" in probe.stderr
    frame = scan_kamino(kamino_root).frames[0]
    _, images, _ = load_frames([frame], None)
    camera = tmp_path / "camera.png"
    cv2.imwrite(str(camera), cv2.cvtColor(images[0], cv2.COLOR_RGB2BGR))
    for kind in ("int8", "uint8"):
        out = tmp_path / f"{kind}.png"
        run = isolated(str(script), str(built[kind]), str(camera), str(out))
        assert run.returncode == 0, run.stderr
        got = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
        # eval's labels: the frame at the model size through the package's predictor
        _, small, _ = load_frames([frame], (65, 97))
        expected = OrtPredictor(built[kind], threads=1)(small)[0]
        assert np.array_equal(got, colourise(expected)), kind


def test_input_size_is_read_in_the_inputs_layout() -> None:
    """NHWC puts H×W at 1–2, NCHW at 2–3; the metadata's own size wins; symbolic H×W is unknown."""
    assert input_size(InputSpec.of("uint8_nhwc"), [1, 65, 97, 3]) == (65, 97)
    assert input_size(InputSpec.of("float_nchw"), [1, 3, 65, 97]) == (65, 97)
    assert input_size(InputSpec.of("float_nchw"), ["batch", 3, "h", "w"]) is None
    recorded = InputSpec.of("float_nchw", height=10, width=20)
    assert input_size(recorded, ["batch", 3, "h", "w"]) == (10, 20)
