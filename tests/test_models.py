"""The model zoo against the thesis's parameter table, and its shapes at a small input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from cmsnet_export.cli import main
from cmsnet_export.errors import CmsnetError
from cmsnet_export.models import ARRANGEMENTS, ArrangementConfig, arrangement, build
from cmsnet_export.models.cmsnet import LEGACY_GRAPH
from cmsnet_export.models.mobilenetv2 import block_patterns
from cmsnet_export.models.padding import TFPaddedConv2d, same_pads

# Keras-style counts (thousands, truncated) from the thesis, 10 classes.
THESIS_PARAMS_K = {
    "CM0": 2144, "CM1": 2033, "CM2": 4408, "CM3": 2144, "CM4": 2033,
    "CM5": 4408, "CM6": 2150, "CM7": 2039, "CM8": 4414,
}  # fmt: skip
#: The exact Keras-style counts docs/models.md's zoo table states.
README_PARAMS = {
    "CM0": 2_144_586, "CM1": 2_033_034, "CM2": 4_408_138, "CM3": 2_144_586, "CM4": 2_033_034,
    "CM5": 4_408_138, "CM6": 2_150_698, "CM7": 2_039_146, "CM8": 4_414_250,
}  # fmt: skip
SMALL = (65, 97)


@pytest.mark.parametrize("name", list(THESIS_PARAMS_K))
def test_info_json_reproduces_thesis_table(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    main(["info", name, "--json", "--input", "65x97"])
    d = json.loads(capsys.readouterr().out)
    assert d["params_keras"] // 1000 == THESIS_PARAMS_K[name]
    assert d["params_keras"] == README_PARAMS[name]
    assert d["params"] < d["params_keras"]  # running mean/var are not torch parameters
    assert d["arrangement"] == name
    assert d["num_classes"] == 10 and d["input_size"] == [65, 97]
    cfg = ARRANGEMENTS[name]
    assert (d["output_stride"], d["pyramid"], d["shortcut"]) == (
        cfg.output_stride, cfg.pyramid, cfg.shortcut,
    )  # fmt: skip
    # counted independently: torch's FLOP counter (2 FLOPs per multiply-accumulate)
    model = build(name, input_size=(65, 97)).eval()
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(torch.zeros(1, 3, 65, 97))
    assert d["macs"] == counter.get_flop_counts()["Global"][torch.ops.aten.convolution] // 2 > 0


def test_macs_at_full_size_match_hand_count_of_the_stem() -> None:
    d = json.loads(_info("CM3"))
    stem = d["layers"][0]
    # 3×3 conv, 3→32, stride 2: output 242×385, each output sums 3·3·3 products
    assert stem["out_shape"] == [32, 242, 385]
    assert stem["macs"] == 32 * 242 * 385 * 27


def _info(name: str) -> str:
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        main(["info", name, "--json"])
    return buf.getvalue()


@pytest.mark.parametrize("name", list(ARRANGEMENTS))
def test_every_arrangement_builds_and_outputs_probabilities(name: str) -> None:
    model = build(name, input_size=SMALL).eval()
    with torch.no_grad():
        out = model(torch.randn(2, 3, *SMALL))
    assert out.shape == (2, 10, *SMALL)
    torch.testing.assert_close(out.sum(dim=1), torch.ones(2, *SMALL))


def test_os8_features_are_twice_os16() -> None:
    x = torch.randn(1, 3, 129, 193)
    with torch.no_grad():
        f16 = build("CM3").eval().backbone(x)[1]
        f8 = build("CM0").eval().backbone(x)[1]
    assert f16.shape[1] == f8.shape[1] == 320
    assert f8.shape[-2:] == (2 * f16.shape[-2] - 1, 2 * f16.shape[-1] - 1) or f8.shape[-2:] == (
        2 * f16.shape[-2], 2 * f16.shape[-1],
    )  # fmt: skip


def test_shortcut_logits_are_stride_8() -> None:
    model = build("CM6").eval()
    with torch.no_grad():
        logits = model.logits(torch.randn(1, 3, 128, 192))
    assert logits.shape[-2:] == (16, 24)


def test_custom_config_builds_other_combinations() -> None:
    cfg = ArrangementConfig(output_stride=8, pyramid="aspp", num_classes=4, input_size=SMALL)
    model = build(cfg).eval()
    assert cfg.name == "CM2"  # the name is the layer pattern; classes and size are free
    with torch.no_grad():
        assert model(torch.randn(1, 3, *SMALL)).shape == (1, 4, *SMALL)


def test_invalid_combinations_are_refused() -> None:
    with pytest.raises(ValueError, match="shortcut exists only at output stride 16"):
        ArrangementConfig(output_stride=8, shortcut=True)
    with pytest.raises(ValueError, match="pyramid"):
        ArrangementConfig(pyramid="fpn")  # type: ignore[arg-type]
    with pytest.raises(CmsnetError, match="unknown arrangement"):
        arrangement("CM9")


def test_info_cli_rejects_unknown_arrangement(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["info", "CM42"])
    assert exc.value.code == 2
    assert "unknown arrangement 'CM42'" in capsys.readouterr().err


@pytest.mark.parametrize("backbone", ["resnet50", "vgg16"])
def test_other_backbones_dilate_the_same_way(backbone: str) -> None:
    x = torch.randn(1, 3, 64, 96)
    shapes = {}
    for os in (8, 16):
        cfg = ArrangementConfig(backbone=backbone, output_stride=os, input_size=(64, 96))  # type: ignore[arg-type]
        model = build(cfg).eval()
        with torch.no_grad():
            low, features = model.backbone(x)
            assert model(x).shape == (1, 10, 64, 96)
        shapes[os] = features.shape[-2:]
        assert low.shape[-2:] == (8, 12)  # stride-8 features for the shortcut
    assert shapes[16] == (4, 6) and shapes[8] == (8, 12)
    shortcut = build(ArrangementConfig(backbone=backbone, shortcut=True, input_size=(64, 96)))  # type: ignore[arg-type]
    with torch.no_grad():
        assert shortcut.eval()(x).shape == (1, 10, 64, 96)


# --- graph modes (TensorFlow padding, Keras dilation), without TensorFlow -----------------------


@pytest.mark.parametrize(
    ("size", "pads"),
    [(483, (1, 1)), (769, (1, 1)), (242, (0, 1)), (385, (1, 1)), (240, (0, 1)), (1, (1, 1))],
)
def test_tensorflow_same_pads_put_the_odd_row_at_the_bottom(size: int, pads: tuple) -> None:
    # a stride-2 3×3 conv: TensorFlow pads an odd side (1, 1) and an even side (0, 1)
    assert same_pads(size, kernel=3, stride=2) == pads
    assert same_pads(size, kernel=3, stride=1) == (1, 1)


@pytest.mark.parametrize(("height", "width"), [(8, 12), (9, 13), (8, 13)])
def test_tf_padded_conv_samples_tensorflows_grid(height: int, width: int) -> None:
    """A centre-tap kernel reads the pixel under each window's centre: with pads (0, 1) an even
    side's centres are the odd rows, with (1, 1) an odd side's are the even rows."""
    conv = TFPaddedConv2d(1, 1, 3, 2, 0, bias=False, pad_stride=2)
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[0, 0, 1, 1] = 1.0
        x = torch.randn(1, 1, height, width)
        y = conv(x)
    rows = slice(1, None, 2) if height % 2 == 0 else slice(0, None, 2)
    cols = slice(1, None, 2) if width % 2 == 0 else slice(0, None, 2)
    torch.testing.assert_close(y, x[..., rows, cols], rtol=0, atol=0)


def test_keras_dilation_keeps_the_destrided_block_at_rate_1() -> None:
    keras, deeplab = block_patterns(8, "keras"), block_patterns(8, "deeplab")
    assert [(p.stride, p.dilation) for p in keras[6:8]] == [(1, 1), (1, 2)]
    assert {p.dilation for p in keras[7:13]} == {2} and {p.dilation for p in keras[14:]} == {4}
    assert (keras[13].stride, keras[13].dilation) == (1, 1)  # the thesis's code: rate 1
    assert (deeplab[13].stride, deeplab[13].dilation) == (1, 2)  # its docstring, and DeepLab
    assert [p.dilation for p in block_patterns(16, "keras")[13:]] == [1, 2, 2, 2]
    # the built network carries the pattern in its depthwise convs
    blocks = build("CM0", input_size=SMALL).backbone.blocks
    assert [blocks[i].conv[1][0].dilation for i in (12, 13, 14)] == [(2, 2), (1, 1), (4, 4)]
    legacy = build(ArrangementConfig(output_stride=8, **LEGACY_GRAPH)).backbone.blocks
    assert legacy[13].conv[1][0].dilation == (2, 2)


@pytest.mark.parametrize("padding", ["tensorflow", "symmetric"])
def test_padding_is_in_the_exported_convs_pads(padding: str, tmp_path: Path) -> None:
    """CM1 (SPP, whose pooling window comes from the feature size) exports in either padding,
    with a dynamic batch, the padding in each Conv's own pads (asymmetric where TensorFlow pads
    (0, 1)), and runs as PyTorch does."""
    import onnx
    import onnxruntime as ort

    from cmsnet_export.steps.base import StepContext
    from cmsnet_export.steps.export import ExportConfig
    from cmsnet_export.steps.export import apply as export

    size = (67, 97)  # the stem's output is 34×49: TensorFlow pads block 1 (0, 1) high, (1, 1) wide
    model = build(arrangement("CM1", input_size=size, padding=padding)).eval()
    model.output = "logits"
    ctx = StepContext(
        model=model, reference=model, class_names=[], input_size=size, workdir=tmp_path,
        data=None, eval_frames=[], load=None,  # type: ignore[arg-type]
    )  # fmt: skip
    export(ExportConfig(opset=17, simplify=True, dynamic_batch=True), ctx)
    graph = onnx.load(str(ctx.onnx_path))
    assert not [n.op_type for n in graph.graph.node if n.op_type == "Pad"]
    pads = [
        list(a.ints) for n in graph.graph.node if n.op_type == "Conv"
        for a in n.attribute if a.name == "pads"
    ]  # fmt: skip
    assert [1, 1, 1, 1] in pads  # (top, left, bottom, right)
    assert ([0, 1, 1, 1] in pads) == (padding == "tensorflow")
    x = torch.randn(2, 3, *size)
    session = ort.InferenceSession(str(ctx.onnx_path), providers=["CPUExecutionProvider"])
    (ours,) = session.run(None, {"image": x.numpy()})
    with torch.no_grad():
        np.testing.assert_allclose(ours, model(x).numpy(), rtol=0, atol=1e-4)


def test_build_overrides_a_configs_fields() -> None:
    config = arrangement("CM3")
    assert build(config, input_size=(64, 96)).config.input_size == (64, 96)
    with pytest.raises(ValueError):
        build(config, output_stride=5)


def test_a_network_saved_in_two_processes_is_one_file(tmp_path: Path) -> None:
    """safetensors orders its header's metadata at random per process; the checkpoint does not
    (an artefact records its checkpoint's sha256, so the same weights must be the same file)."""
    import hashlib
    import subprocess
    import sys

    script = (
        "import sys, torch\n"
        "from cmsnet_export.checkpoint import save_checkpoint\n"
        "from cmsnet_export.models import build\n"
        "torch.manual_seed(0)\n"
        "save_checkpoint(build('CM3', input_size=(32, 48)), sys.argv[1])\n"
    )
    digests = set()
    for i in range(6):  # 2 keys: an unsorted header passes six times by chance 1 in 32
        path = tmp_path / f"{i}.safetensors"
        # a fresh interpreter imports torch and builds CM3: seconds, more on two loaded cores
        subprocess.run([sys.executable, "-c", script, str(path)], check=True, timeout=120)
        digests.add(hashlib.sha256(path.read_bytes()).hexdigest())
    assert len(digests) == 1


@pytest.mark.parametrize("dilation", ["keras", "deeplab"])
@pytest.mark.parametrize("padding", ["tensorflow", "symmetric"])
def test_cm0_converted_to_os16_computes_exactly_what_cm3_does(padding: str, dilation: str) -> None:
    """CM0's weights in a CM3 built in the same graph mode are the reference: the conversion
    must give its TF-padded convs (block 6 regains its stride, block 13's kept pad is scaled
    for OS16) what the builder gives them. Even sides, so TensorFlow's pads are asymmetric."""
    from cmsnet_export.steps.output_stride import convert

    size = (64, 96)
    torch.manual_seed(0)
    cm0 = build("CM0", input_size=size, padding=padding, dilation=dilation)
    for m in cm0.modules():  # BN that is not the identity, so every layer's output counts
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.data.uniform_(0.5, 1.5)
    cm3 = build("CM3", input_size=size, padding=padding, dilation=dilation)
    cm3.load_state_dict(cm0.state_dict())
    convert(cm0, 16)
    x = torch.randn(1, 3, *size)
    with torch.no_grad():
        got, want = cm0.eval().logits(x), cm3.eval().logits(x)
    assert got.shape == want.shape
    assert torch.equal(got, want)
