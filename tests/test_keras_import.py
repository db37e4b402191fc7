"""Keras weights imported exactly, proven against TensorFlow itself (needs the ``keras`` extra).

Each arrangement is built in Keras (tests/keras_builder.py: Keras's own MobileNetV2, config
edited as the thesis's code does, the thesis's head names), its weights and BatchNorm statistics
randomised, saved, imported through the CLI, exported to ONNX with the softmax removed and run in
ONNX Runtime on a real Kamino frame; Keras's own ``predict`` is the reference.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")  # Keras 2, what the thesis trained with
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
pytest.importorskip("tensorflow")
tf_keras = pytest.importorskip("tf_keras")

import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402

from cmsnet_export.checkpoint import load_checkpoint  # noqa: E402
from cmsnet_export.cli import main  # noqa: E402
from cmsnet_export.data.kamino import load_frame, scan_kamino  # noqa: E402
from cmsnet_export.steps.base import StepContext  # noqa: E402
from cmsnet_export.steps.export import ExportConfig  # noqa: E402
from cmsnet_export.steps.export import apply as export  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from keras_builder import ROWS, build_backbone, build_cmsnet, randomise, spread_labels  # noqa: E402

# The thesis's parameter table (Keras count_params, 10 classes), as in docs/models.md's zoo table.
THESIS_PARAMS = {
    "CM0": 2_144_586, "CM1": 2_033_034, "CM2": 4_408_138, "CM3": 2_144_586, "CM4": 2_033_034,
    "CM5": 4_408_138, "CM6": 2_150_698, "CM7": 2_039_146, "CM8": 4_414_250,
}  # fmt: skip
SIZES = {"thesis": (483, 769), "even": (240, 384)}


@dataclass
class KerasRun:
    """One randomised Keras CMSNet: its weights file, Keras's logits and parameter count."""

    weights: Path
    logits: np.ndarray  # H×W×C, Keras predict, softmax removed
    params: int
    model: Any


@pytest.fixture(scope="session")
def frames(kamino_root: Path) -> dict[str, np.ndarray]:
    """A real Kamino frame at each test size, normalised as the thesis does (H×W×3)."""
    frame = scan_kamino(kamino_root).frames[0]
    return {
        k: load_frame(frame, size)[0].astype(np.float32) / 127.5 - 1 for k, size in SIZES.items()
    }


@pytest.fixture(scope="session")
def keras_cmsnet(frames: dict[str, np.ndarray], tmp_path_factory: pytest.TempPathFactory) -> Any:
    """``get(name, size_key)``: built once per session, on one Keras backbone per stride and size
    (randomised once; each arrangement's heads get their own random weights)."""
    folder = tmp_path_factory.mktemp("keras")
    runs: dict[tuple[str, str], KerasRun] = {}
    backbones: dict[tuple[int, str], Any] = {}

    def get(name: str, size: str) -> KerasRun:
        if (name, size) not in runs:
            stride = ROWS[name][0]
            if (stride, size) not in backbones:
                backbones[stride, size] = build_backbone(tf_keras, SIZES[size], stride)
                randomise(backbones[stride, size], seed=100 + len(backbones))
            backbone = backbones[stride, size]
            model, logits_model = build_cmsnet(tf_keras, name, SIZES[size], backbone=backbone)
            randomise(model, seed=len(runs), keep=backbone)
            spread_labels(model, logits_model, frames[size])
            path = folder / f"{name}-{size}.h5"
            model.save_weights(path)
            logits = np.asarray(logits_model.predict(frames[size][None], verbose=0))[0]
            runs[name, size] = KerasRun(path, logits, model.count_params(), model)
        return runs[name, size]

    return get


def import_cli(weights: Path, name: str, size: tuple[int, int], out: Path, *extra: str) -> None:
    main(["import-keras", str(weights), "--arrangement", name, "--input", "x".join(map(str, size)),
          "--out", str(out), *extra])  # fmt: skip


def onnx_logits(checkpoint: Path, workdir: Path, image: np.ndarray) -> tuple[np.ndarray, Any]:
    """Export the checkpoint with the softmax removed, run it in ONNX Runtime: (H×W×C, graph)."""
    ckpt = load_checkpoint(checkpoint)
    ckpt.model.output = "logits"
    workdir.mkdir(parents=True, exist_ok=True)
    ctx = StepContext(
        model=ckpt.model, reference=ckpt.model, class_names=ckpt.class_names,
        input_size=ckpt.config.input_size, workdir=workdir, data=None, eval_frames=[], load=None,  # type: ignore[arg-type]
    )  # fmt: skip
    export(ExportConfig(opset=17, simplify=True), ctx)
    session = ort.InferenceSession(str(ctx.onnx_path), providers=["CPUExecutionProvider"])
    (out,) = session.run(None, {"image": image.transpose(2, 0, 1)[None].copy()})
    return out[0].transpose(1, 2, 0), onnx.load(str(ctx.onnx_path))


def assert_same_tensors(a: Path, b: Path) -> None:
    """Two checkpoints imported from two formats of one Keras model hold the very same tensors,
    so one export against TensorFlow proves both formats."""
    ta, tb = load_checkpoint(a).model.state_dict(), load_checkpoint(b).model.state_dict()
    assert ta.keys() == tb.keys()
    differ = [k for k in ta if not torch.equal(ta[k], tb[k])]
    assert not differ, differ


def assert_same_network(ours: np.ndarray, keras: np.ndarray) -> None:
    labels = keras.argmax(-1)
    shares = np.bincount(labels.ravel(), minlength=keras.shape[-1]) / labels.size
    assert (shares > 0.01).sum() >= 5, f"labels barely vary over the frame: {shares}"
    assert 0.5 < np.abs(keras).max() < 50  # logits of order 1, so 5e-4 is a tight bound
    assert np.abs(ours - keras).max() <= 5e-4
    assert (ours.argmax(-1) == labels).mean() >= 0.9999


@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("name", list(ROWS))
def test_imported_onnx_matches_tensorflow(
    name: str, size: str, keras_cmsnet: Any, frames: dict[str, np.ndarray], tmp_path: Path
) -> None:
    run = keras_cmsnet(name, size)
    assert run.params == THESIS_PARAMS[name]
    out = tmp_path / "imported.safetensors"
    import_cli(run.weights, name, SIZES[size], out)
    sidecar = json.loads(out.with_suffix(".json").read_text())
    assert sidecar["graph"] == {"padding": "tensorflow", "dilation": "keras"}
    provenance = sidecar["provenance"]
    assert provenance["format"] == "keras-h5" and provenance["keras_version"].startswith("2.")
    assert provenance["layer_map"]["block_13_depthwise/depthwise_kernel"] == (
        "backbone.blocks.13.conv.1.0.weight"
    )
    ours, graph = onnx_logits(out, tmp_path / "onnx", frames[size])
    assert_same_network(ours, run.logits)
    # TensorFlow's padding lives in the Convs' own pads: no Pad node is left after onnxsim
    assert not [n for n in graph.graph.node if n.op_type == "Pad"]
    pads = [
        list(a.ints) for n in graph.graph.node if n.op_type == "Conv"
        for a in n.attribute if a.name == "pads"
    ]  # fmt: skip
    # ONNX pads are (top, left, bottom, right): block 1's input is 242×385 at 483×769, and every
    # stride-2 conv's input is even on both sides at 240×384
    assert ([0, 1, 1, 1] if size == "thesis" else [0, 0, 1, 1]) in pads


def test_keras2_full_model_h5(keras_cmsnet: Any, tmp_path: Path) -> None:
    """A full-model ``.h5`` (weights under ``model_weights/``) imports to exactly the tensors of
    the same model's ``save_weights`` file, which the test above proves against TensorFlow."""
    run = keras_cmsnet("CM5", "even")
    full = tmp_path / "cm5-full.h5"
    run.model.save(full)
    out, weights_only = tmp_path / "cm5.safetensors", tmp_path / "cm5-weights.safetensors"
    import_cli(full, "CM5", SIZES["even"], out)
    import_cli(run.weights, "CM5", SIZES["even"], weights_only)
    assert json.loads(out.with_suffix(".json").read_text())["provenance"]["format"] == (
        "keras-h5-model"
    )
    assert_same_tensors(out, weights_only)


def test_keras3_weights_h5_and_keras_archive(frames: dict[str, np.ndarray], tmp_path: Path) -> None:
    """Keras 3 writes another layout; built and saved in a Keras 3 process (no legacy switch)."""
    np.save(tmp_path / "frame.npy", frames["even"])
    env = {k: v for k, v in os.environ.items() if k != "TF_USE_LEGACY_KERAS"}
    h, w = SIZES["even"]
    builder = Path(__file__).parent / "keras_builder.py"
    args = [sys.executable, str(builder), "CM6", str(h), str(w), str(tmp_path), str(tmp_path / "frame.npy")]  # fmt: skip
    # a fresh process imports TensorFlow and builds and saves CM6 in Keras 3: generous for two
    # loaded cores, and under pytest's 900 s limit
    subprocess.run(args, env=env, check=True, capture_output=True, timeout=600)
    assert (tmp_path / "keras_version").read_text().startswith("3.")
    outs = {}
    for name, fmt in (("model.weights.h5", "keras3-weights-h5"), ("model.keras", "keras3-archive")):
        outs[name] = tmp_path / f"{name}.safetensors"
        import_cli(tmp_path / name, "CM6", SIZES["even"], outs[name])
        sidecar = json.loads(outs[name].with_suffix(".json").read_text())
        assert sidecar["provenance"]["format"] == fmt
    # the .weights.h5 against Keras 3's own predict; the archive holds the same weights file
    ours, _ = onnx_logits(outs["model.weights.h5"], tmp_path / "onnx", frames["even"])
    assert_same_network(ours, np.load(tmp_path / "logits.npy"))
    assert_same_tensors(outs["model.keras"], outs["model.weights.h5"])


def _edit_copy(source: Path, target: Path, edit: Any) -> Path:
    import shutil

    import h5py

    shutil.copy(source, target)
    with h5py.File(target, "r+") as h5:
        edit(h5)
    return target


def _drop_layer(h5: Any, layer: str) -> None:
    del h5[layer]
    h5.attrs["layer_names"] = [n for n in h5.attrs["layer_names"] if str(n) != layer]


def _add_layer(h5: Any, layer: str) -> None:
    h5.create_group(f"{layer}/{layer}").create_dataset("kernel:0", data=np.zeros((1, 1, 8, 8)))
    h5[layer].attrs["weight_names"] = [f"{layer}/kernel:0"]
    h5.attrs["layer_names"] = [*map(str, h5.attrs["layer_names"]), layer]


def _replace(h5: Any, dataset: str, value: np.ndarray) -> None:
    del h5[dataset]
    h5[dataset] = value


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing", "missing layer block_13_depthwise for CM3"),
        ("unexpected", "unexpected layers extra_conv for CM3"),
        ("shape", "layer block_3_project/kernel: shape (1, 1, 144, 40) in the file, CM3 needs (1, 1, 144, 32)"),
        ("nan", "layer spp_concat_project/bias: NaN or Inf in the weights"),
        ("optimizer", "holds no Keras model weights (top-level groups: optimizer_weights"),
        ("truncated", "not a readable Keras weights file"),
        ("arrangement", "the file holds a ASPP CMSNet, not CM3 (GPP); it fits CM2 or CM5"),
        ("classes", "layer segmentation has 10 classes, but 5 were asked for"),
    ],
)  # fmt: skip
def test_bad_keras_files_fail_with_one_line(
    case: str, message: str, keras_cmsnet: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import h5py

    good = keras_cmsnet("CM3", "even").weights
    bad = tmp_path / f"{case}.h5"
    extra: tuple[str, ...] = ()
    project = "block_3_project/block_3_project/kernel:0"
    if case == "missing":
        _edit_copy(good, bad, lambda h5: _drop_layer(h5, "block_13_depthwise"))
    elif case == "unexpected":
        _edit_copy(good, bad, lambda h5: _add_layer(h5, "extra_conv"))
    elif case == "shape":
        _edit_copy(good, bad, lambda h5: _replace(h5, project, np.zeros((1, 1, 144, 40))))
    elif case == "nan":
        bias = "spp_concat_project/spp_concat_project/bias:0"
        _edit_copy(good, bad, lambda h5: _replace(h5, bias, np.full(256, np.nan)))
    elif case == "optimizer":
        with h5py.File(bad, "w") as h5:
            h5.create_group("optimizer_weights").create_dataset("iter:0", data=np.int64(3))
    elif case == "truncated":
        bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif case == "arrangement":
        bad = keras_cmsnet("CM5", "even").weights
    else:
        bad, extra = good, ("--classes", "5")
    out = tmp_path / "out.safetensors"
    with pytest.raises(SystemExit) as exit_info:
        import_cli(bad, "CM3", SIZES["even"], out, *extra)
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: ") and message in lines[0]
    assert not list(tmp_path.glob("out*"))  # nothing half-written


#: The steps after the import: cm3_int8's, and cm3_pruned_int8's lossy prefix (a pruned and
#: distilled Keras network, exported).
KERAS_RECIPES = {
    "int8": """  - remove: {softmax: argmax, dropout: true}
  - fuse_bn: {}
  - export: {opset: 17, simplify: true, dynamic_batch: true}
  - quantize:
      calibration: {frames: 4, split: train, method: percentile, percentile: 99.99}
      per_channel: true
      target: onnxruntime
""",
    "pruned": """  - remove: {softmax: argmax, dropout: true}
  - prune: {ratio: 0.5, importance: l1}
  - finetune: {steps: 2, batch_size: 2, crop: null, recalibrate_bn: 1, val: {split: val, count: 2}}
  - fuse_bn: {}
  - export: {opset: 17, simplify: true, dynamic_batch: true}
""",
}


@pytest.mark.parametrize("steps", sorted(KERAS_RECIPES))
def test_keras_weights_through_a_recipe(
    keras_cmsnet: Any, tiny_data: Path, tmp_path: Path, steps: str
) -> None:
    """``model: {keras_weights: …}`` in a shipped-style recipe, at a small input, end to end."""
    from cmsnet_export.bench import sha256
    from cmsnet_export.pipeline import run_recipe

    weights = keras_cmsnet("CM3", "even").weights  # weights fit any input size; run at 65×97
    recipe = tmp_path / f"keras_{steps}.yaml"
    recipe.write_text(
        f"""name: keras_{steps}
model: {{keras_weights: {weights}, arrangement: CM3, input_size: [65, 97]}}
data: {{root: {tiny_data}, eval_split: test}}
steps:
{KERAS_RECIPES[steps]}report:
  latency: {{iterations: 3, warmup: 1, batches: [1], threads: 1}}
  examples: 1
"""
    )
    folder = run_recipe(recipe, out_dir=tmp_path / "out", log=lambda _: None)
    report = json.loads((folder / "report.json").read_text())
    assert report["model"]["config"]["padding"] == "tensorflow"
    assert report["model"]["input_shape"] == [1, 3, 65, 97]
    assert report["model"]["provenance"]["source_sha256"] == sha256(weights)
    assert report["model"]["checkpoint_sha256"] == sha256(weights)
    assert report["accuracy"]["miou_drop_pp"] is not None
    if steps == "int8":
        assert report["artifact"] == "model.int8.onnx" and report["precision"] == "int8"
        ops = {n.op_type for n in onnx.load(str(folder / "model.int8.onnx")).graph.node}
        assert {"QuantizeLinear", "DequantizeLinear"} <= ops
        return
    prune = next(s for s in report["steps"] if s["name"] == "prune")["checks"]
    widths = {name: w["after"] for name, w in prune["channels"].items()}
    assert all(w < prune["channels"][n]["before"] for n, w in widths.items())
    # the artefact holds each width where the report puts it: in the group's conv (the export
    # keeps the module's name on its weight) and, for an expansion, in the depthwise conv it feeds
    graph = onnx.load(str(folder / "model.onnx")).graph
    conv_weights = {n.input[1] for n in graph.node if n.op_type == "Conv"}
    out_channels = {i.name: int(i.dims[0]) for i in graph.initializer if i.name in conv_weights}
    for name, width in widths.items():
        for layer in {name, name.replace(".conv.0.0", ".conv.1.0")}:
            assert out_channels[f"model.{layer}.weight"] == width, layer
