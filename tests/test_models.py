"""The model zoo against the thesis's parameter table, and its shapes at a small input."""

from __future__ import annotations

import json

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from cmsnet_export.cli import main
from cmsnet_export.errors import CmsnetError
from cmsnet_export.models import ARRANGEMENTS, ArrangementConfig, arrangement, build

# Keras-style counts (thousands, truncated) from the thesis, 10 classes.
THESIS_PARAMS_K = {
    "CM0": 2144, "CM1": 2033, "CM2": 4408, "CM3": 2144, "CM4": 2033,
    "CM5": 4408, "CM6": 2150, "CM7": 2039, "CM8": 4414,
}  # fmt: skip
#: The exact Keras-style counts the README's model-zoo table states.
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
