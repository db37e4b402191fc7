"""Training (seeded, resumable) and `cmsnet-export eval` on generated frames."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import REPO, TINY_INPUT, confusion, mean_iou

from cmsnet_export.checkpoint import load_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, normalise_batch, scan_kamino


def _train_yaml(tmp_path: Path, data: Path, epochs: int = 2) -> Path:
    path = tmp_path / "train.yaml"
    path.write_text(
        f"arrangement: CM3\ninput_size: [{TINY_INPUT[0]}, {TINY_INPUT[1]}]\n"
        f"augment: {{crop: null}}\ndata: {{root: {data}}}\noutput: out/m.safetensors\n"
        f"epochs: {epochs}\nbatch_size: 4\nval_every: 1\nclass_weights: median_frequency\n"
    )
    return path


def test_training_resumes_from_the_saved_step(
    tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _train_yaml(tmp_path, tiny_data)
    main(["train", str(config), "--max-steps", "2"])
    resume = tmp_path / "out" / "m.resume.safetensors"
    assert resume.exists() and not (tmp_path / "out" / "m.safetensors").exists()
    main(["train", str(config)])
    err = capsys.readouterr().err
    assert "resuming" in err and "at step 2/6" in err
    ckpt = load_checkpoint(tmp_path / "out" / "m.safetensors")
    assert not resume.exists()
    assert ckpt.config.name == "CM3" and ckpt.meta["steps"] == 6 and ckpt.meta["seed"] == 0
    assert ckpt.meta["data"]["frames"]["split"]["train"] > 0
    assert set(ckpt.meta["metrics"]["test"]) >= {"miou", "per_class", "per_condition"}


def test_changed_config_refuses_stale_resume_state(
    tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _train_yaml(tmp_path, tiny_data)
    main(["train", str(config), "--max-steps", "1"])
    config.write_text(config.read_text().replace("epochs: 2", "epochs: 3"))
    with pytest.raises(SystemExit):
        main(["train", str(config)])
    assert "different training config" in capsys.readouterr().err


def test_train_yaml_typo_is_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "t.yaml"
    path.write_text("arrangement: CM3\nepochz: 3\n")
    with pytest.raises(SystemExit):
        main(["train", str(path)])
    assert f"{path}: epochz: unknown key" in capsys.readouterr().err


def test_eval_prints_per_class_and_per_condition(
    tiny_checkpoint: Path, tiny_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    main(["eval", str(tiny_checkpoint), "--data", str(tiny_data), "--split", "test", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] >= 1 and result["split"] == "test"
    assert set(result["per_class"]) >= {"background", "road", "car", "person"}
    assert "off-road" in result["per_condition"] or "unpaved" in result["per_condition"]
    assert result["data"].startswith("kamino root")
    # the figures are the checkpoint's on the test split, recomputed here
    checkpoint = load_checkpoint(tiny_checkpoint)
    frames = scan_kamino(tiny_data).split("test")
    _, images, truth = load_frames(frames, TINY_INPUT)
    with torch.inference_mode():
        labels = checkpoint.model(torch.from_numpy(normalise_batch(images))).argmax(1).numpy()
    matrix = confusion(truth, labels, len(checkpoint.class_names))
    assert result["frames"] == len(frames)
    assert result["miou"] == pytest.approx(mean_iou(matrix), abs=1e-9)
    road = checkpoint.class_names.index("road")
    union = matrix[road].sum() + matrix[:, road].sum() - matrix[road, road]
    assert result["per_class"]["road"]["iou"] == pytest.approx(matrix[road, road] / union)


def test_eval_of_an_onnx_file_reads_its_input_size(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from conftest import write_recipe

    recipe = write_recipe(
        tmp_path / "e.yaml",
        tiny_checkpoint,
        tiny_data,
        "  - remove: {softmax: argmax}\n  - export: {}\n",
    )
    main([str(recipe), "--out", str(tmp_path / "out")])
    capsys.readouterr()
    main(["eval", str(tmp_path / "out" / "e" / "model.onnx"), "--data", str(tiny_data), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["input_size"] == list(TINY_INPUT)


@pytest.mark.skipif(
    not (REPO / "artifacts/checkpoints/cm3.safetensors").exists(), reason="no shipped checkpoint"
)
def test_shipped_cm3_evaluates_on_generated_frames(
    tiny_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    main(
        [
            "eval",
            str(REPO / "artifacts/checkpoints/cm3.safetensors"),
            "--data",
            str(tiny_data),
            "--frames",
            "2",
            "--json",
        ]
    )
    result = json.loads(capsys.readouterr().out)
    assert result["input_size"] == [483, 769] and result["frames"] == 2
    assert result["per_class"]["road"]["iou"] is not None


def test_another_arrangement_starts_from_a_checkpoints_backbone(
    tiny_data: Path, tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """CM5 (ASPP) cannot take CM3's head, so `init` alone is refused with one line naming the
    file; `init_from: backbone` starts CM5 from CM3's MobileNetV2 and a fresh head."""
    from safetensors.torch import load_file

    path = tmp_path / "cm5.yaml"
    path.write_text(
        f"arrangement: CM5\ninput_size: [{TINY_INPUT[0]}, {TINY_INPUT[1]}]\n"
        f"augment: {{crop: null}}\ndata: {{root: {tiny_data}}}\noutput: out/cm5.safetensors\n"
        f"init: {tiny_checkpoint}\nepochs: 1\nbatch_size: 4\nlr: 1.0e-9\nweight_decay: 0\n"
    )
    with pytest.raises(SystemExit) as exc:
        main(["train", str(path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"{tiny_checkpoint}" in err and "init_from: backbone" in err
    assert not (tmp_path / "out" / "cm5.safetensors").exists()

    path.write_text(path.read_text() + "init_from: backbone\n")
    main(["train", str(path), "--max-steps", "1"])
    started = load_file(str(tmp_path / "out" / "cm5.resume.safetensors"))
    source = dict(load_checkpoint(tiny_checkpoint).model.named_parameters())
    backbone = [k for k in source if k.startswith("backbone.")]
    assert len(backbone) > 100
    for key in backbone:  # one step at lr 1e-9 leaves the weights where CM3 had them (BN's
        # running statistics do move: the step runs in train mode)
        assert torch.allclose(started[f"model.{key}"], source[key].detach(), atol=1e-6), key
    # the classifier has CM3's shape too, but the head starts fresh: it was not taken
    assert not torch.allclose(
        started["model.classifier.weight"], source["classifier.weight"].detach()
    )
