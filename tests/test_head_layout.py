"""The head_layout step, through the CLI: the channels-last head gives the file's labels, its
check catches a head that does not, and a recipe that misplaces it is one clear error."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from conftest import shipped_cm3_at, write_recipe
from onnx import helper

from cmsnet_export.artefact_metadata import prepare_input, read_metadata
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.steps import head_layout

HAS_OPENVINO = importlib.util.find_spec("openvino") is not None
SIZE = (121, 193)
EXACT = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"
QUANTIZE = "  - quantize: {calibration: {frames: 4}}\n"
LAYOUT = "  - head_layout: {check_frames: 2}\n"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # the trained CM3 at a quarter of its input: labels that vary over a frame
    return shipped_cm3_at(SIZE, tmp_path_factory.mktemp("head"))


def _run(folder: Path, name: str, checkpoint: Path, data: Path, steps: str) -> Path:
    main(
        [str(write_recipe(folder / f"{name}.yaml", checkpoint, data, steps)), "--out", str(folder)]
    )
    return folder / name


def _labels(path: Path, data: Path) -> np.ndarray:
    """Every frame's labels from ``path`` in ONNX Runtime, fed here one frame at a time."""
    metadata = read_metadata(path)
    assert metadata is not None
    _, images, _ = load_frames(scan_kamino(data).frames, SIZE)
    x = prepare_input(images, metadata.input)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return np.concatenate([session.run(None, {name: x[i : i + 1]})[0] for i in range(len(x))])


def _argmax_axis(path: Path) -> int:
    graph = onnx.load(str(path)).graph
    (argmax,) = [n for n in graph.node if n.op_type == "ArgMax"]
    return {a.name: helper.get_attribute_value(a) for a in argmax.attribute}["axis"]


def test_the_channels_last_head_labels_every_pixel_as_the_int8_file_did(
    checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    plain = _run(tmp_path, "plain", checkpoint, tiny_data, EXACT + QUANTIZE)
    laid = _run(tmp_path, "laid", checkpoint, tiny_data, EXACT + QUANTIZE + LAYOUT)
    artefact = laid / "model.int8.onnx"
    assert _argmax_axis(artefact) == 3 and _argmax_axis(plain / "model.int8.onnx") == 1
    assert _argmax_axis(laid / "model.onnx") == 1  # the FP32 export stays as exported
    # all 16 frames, 14 of which the step's check did not see, computed here
    before, after = _labels(plain / "model.int8.onnx", tiny_data), _labels(artefact, tiny_data)
    assert before.shape == after.shape and np.array_equal(before, after)
    assert len(np.unique(before)) > 2
    report = json.loads((laid / "report.json").read_text())
    step = next(s for s in report["steps"] if s["name"] == "head_layout")
    assert step["checks"]["pixels"] == 2 * SIZE[0] * SIZE[1]
    assert step["checks"]["pixels_differing"] == 0
    assert report["files"].keys() == json.loads((plain / "report.json").read_text())["files"].keys()


def test_a_head_that_labels_otherwise_fails_the_recipe(
    checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    real = head_layout.channels_last_head

    def nearest(model: onnx.ModelProto, form: str) -> onnx.ModelProto:  # planted: another resize
        out = real(model, form)
        resize = [n for n in out.graph.node if n.op_type == "Resize"][-1]
        for attribute in resize.attribute:
            if attribute.name == "mode":
                attribute.s = b"nearest"
        return out

    monkeypatch.setattr(head_layout, "channels_last_head", nearest)
    recipe = write_recipe(tmp_path / "wrong.yaml", checkpoint, tiny_data, EXACT + LAYOUT)
    with pytest.raises(SystemExit) as exc:
        main([str(recipe), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "wrong.yaml" in err and "differently" in err
    assert "Traceback" not in err and not (tmp_path / "wrong").exists()


@pytest.mark.parametrize(
    ("steps", "extra", "words"),
    [
        (EXACT + LAYOUT + QUANTIZE, "", "must be the last step"),
        (EXACT + LAYOUT, "target: tensorrt-10\n", "TensorRT"),
    ],
    ids=["before_quantize", "tensorrt_target"],
)
def test_a_misplaced_head_layout_is_one_clear_error(
    checkpoint: Path, tiny_data: Path, tmp_path: Path, capsys, steps: str, extra: str, words: str
) -> None:
    recipe = write_recipe(tmp_path / "misplaced.yaml", checkpoint, tiny_data, steps, extra)
    with pytest.raises(SystemExit) as exc:
        main([str(recipe), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "misplaced.yaml" in err and words in err, err
    assert "Traceback" not in err and not (tmp_path / "misplaced").exists()


@pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed (the [openvino] extra)")
def test_an_openvino_target_gets_the_argmax_form_with_the_same_labels(
    checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    from cmsnet_export.runtimes import OpenVinoPredictor

    plain = _run(tmp_path, "plain", checkpoint, tiny_data, EXACT)
    recipe = write_recipe(
        tmp_path / "ov.yaml", checkpoint, tiny_data, EXACT + LAYOUT, "target: openvino-cpu\n"
    )
    main([str(recipe), "--out", str(tmp_path)])
    artefact = tmp_path / "ov" / "model.onnx"
    step = next(
        s
        for s in json.loads((tmp_path / "ov" / "report.json").read_text())["steps"]
        if s["name"] == "head_layout"
    )
    assert step["checks"]["form"] == "argmax" and step["checks"]["runtime"] == "openvino"
    graph = onnx.load(str(artefact)).graph
    producer = {o: n for n in graph.node for o in n.output}
    transpose = producer[next(n for n in graph.node if n.op_type == "ArgMax").input[0]]
    assert transpose.op_type == "Transpose" and producer[transpose.input[0]].op_type == "Resize"
    assert _argmax_axis(artefact) == 3
    _, images, _ = load_frames(scan_kamino(tiny_data).frames, SIZE)
    ours = OpenVinoPredictor(artefact, threads=1)(images)
    assert np.array_equal(ours, _labels(plain / "model.onnx", tiny_data))
