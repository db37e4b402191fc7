"""Structured pruning and the distillation fine-tune, at a tiny input, through the API and CLI."""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import yaml
from conftest import TINY_INPUT, shipped_cm3_at, write_recipe
from onnx import numpy_helper

from cmsnet_export.checkpoint import save_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.data import load_frames, normalise_batch, scan_kamino
from cmsnet_export.errors import RecipeError
from cmsnet_export.finetune import agreement_with_teacher, recalibrate_batchnorm
from cmsnet_export.models import build, layer_table
from cmsnet_export.pipeline.build import build_context
from cmsnet_export.recipe import load_recipe
from cmsnet_export.steps import STEPS
from cmsnet_export.train import AugmentConfig

PRUNED = """  - remove: {softmax: argmax, dropout: true}
  - prune: {ratio: 0.3, importance: bn_scale, protect: ['backbone.blocks.16*']}
  - finetune: {steps: 2, batch_size: 2, crop: null, frames: {generated: 3}, val: {split: val, count: 2}}
  - fuse_bn: {}
  - export: {opset: 17}
"""


class _Ctx:
    """The two things ``prune`` reads of a context when it needs no frames."""

    def __init__(self, model: object) -> None:
        self.model, self.input_size, self.notes = model, TINY_INPUT, []


@pytest.mark.parametrize("ratio", [0.25, 0.5])
def test_prune_cuts_every_target_layer_by_the_ratio(ratio: float) -> None:
    model = build("CM3", input_size=TINY_INPUT).eval()
    before = {r.name: r for r in layer_table(model, TINY_INPUT)}
    spec = STEPS["prune"]
    result = spec.apply(spec.config(ratio=ratio), _Ctx(model))  # type: ignore[arg-type]
    after = {r.name: r for r in layer_table(model, TINY_INPUT)}
    channels = result.checks["channels"]
    assert len(channels) == 16 + 3  # blocks 1–16 expansions, two GPP branches, projection
    for name, width in channels.items():
        kept = width["after"] / width["before"]
        assert width["after"] % 8 == 0
        assert 1 - ratio - 8 / width["before"] <= kept <= 1 - ratio + 1e-9, name
        # a pruned 1×1 conv's MACs fall exactly with its kept outputs (its inputs are kept)
        if name.startswith("backbone."):
            assert after[name].macs / before[name].macs == pytest.approx(kept)
            assert after[name].out_shape[0] == width["after"]
    untouched = ["backbone.stem.0", "backbone.blocks.0.conv.1.0", "backbone.blocks.2.conv.2.0"]
    for name in untouched:  # block outputs (residual-tied) and the stem keep their width
        assert after[name].out_shape == before[name].out_shape
    assert after["classifier"].out_shape[0] == 10
    total_after = sum(r.macs for r in after.values())
    assert result.checks["macs_after"] == total_after
    assert total_after < (1 - ratio + 0.05) * sum(r.macs for r in before.values())


@pytest.mark.parametrize(("importance", "power"), [("l1", 1), ("group_norm", 2)])
def test_group_importance_keeps_the_channels_of_largest_norm_over_the_coupled_layers(
    importance: str, power: int
) -> None:
    torch.manual_seed(0)
    model = build("CM3", input_size=TINY_INPUT).eval()
    for m in model.modules():  # BN scales that differ, so they weigh in the ranking
        if isinstance(m, torch.nn.BatchNorm2d):
            m.weight.data.uniform_(0.2, 2.0)
    expand, expand_bn, _ = model.backbone.blocks[3].conv[0]
    _, depthwise_bn, _ = model.backbone.blocks[3].conv[1]
    project = model.backbone.blocks[3].conv[2][0]
    # each expansion channel's norm summed over the layers that lose it when it goes, as
    # Torch-Pruning scores them: the expand conv's rows, both BN scales, the projection's
    # columns (the depthwise conv's weights are not among them)
    score = sum(
        w.detach().abs().pow(power).flatten(1).sum(1)
        for w in (expand.weight, project.weight.transpose(0, 1))
    ) + sum(bn.weight.detach().abs().pow(power) for bn in (expand_bn, depthwise_bn))
    rows = expand.weight.detach().flatten(1).clone()
    spec = STEPS["prune"]
    config = spec.config(ratio={"blocks.3": 0.5}, importance=importance)
    spec.apply(config, _Ctx(model))  # type: ignore[arg-type]
    kept_rows = model.backbone.blocks[3].conv[0][0].weight.detach().flatten(1)
    kept = sorted(int(torch.cdist(r[None], rows).argmin()) for r in kept_rows)
    assert kept == sorted(score.argsort(descending=True)[: len(kept_rows)].tolist())


def test_pruned_recipe_exports_with_the_reported_widths(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    recipe = write_recipe(tmp_path / "pruned.yaml", tiny_checkpoint, tiny_data, PRUNED)
    main([str(recipe), "--out", str(tmp_path / "out")])
    folder = tmp_path / "out" / "pruned"
    report = json.loads((folder / "report.json").read_text())
    prune = next(s for s in report["steps"] if s["name"] == "prune")["checks"]
    # protect and the classifier: untouched
    assert prune["channels"]["backbone.blocks.16.conv.0.0"] == {"before": 960, "after": 960}
    assert prune["channels"]["backbone.blocks.15.conv.0.0"]["after"] == 672
    classifier = next(r for r in prune["layers"] if r["name"] == "classifier")
    assert classifier["out_channels_after"] == 10 and classifier["params_after"] < 2570
    # the exported graph holds exactly the reported conv widths
    graph = onnx.load(str(folder / "model.onnx")).graph
    weights = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    onnx_widths = sorted(weights[n.input[1]].shape[0] for n in graph.node if n.op_type == "Conv")
    assert onnx_widths == sorted(r["out_channels_after"] for r in prune["layers"])
    assert report["model"]["macs_artifact_onnx"] == prune["macs_after"]
    session = ort.InferenceSession(str(folder / "model.onnx"), providers=["CPUExecutionProvider"])
    labels = session.run(None, {"image": np.zeros((1, 3, *TINY_INPUT), np.float32)})[0]
    assert labels.shape == (1, *TINY_INPUT)
    tuned = next(s for s in report["steps"] if s["name"] == "finetune")["checks"]
    assert tuned["steps"] == 2 and len(tuned["epoch_seconds"]) == 1 and len(tuned["val"]) == 2
    # the train split plus three generated frames, which the teacher labels
    train = len(scan_kamino(tiny_data).split("train"))
    assert tuned["generated_frames"] == 3 and tuned["frames"] == train + 3
    assert f"on {train} train + 3 generated frames" in report["steps"][2]["changed"]


def test_distillation_brings_the_pruned_network_closer_to_its_teacher(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    steps = (
        "  - prune: {ratio: 0.5}\n"
        "  - finetune: {steps: 16, lr: 0.01, max_grad_norm: 1.0, val: null}\n"
    )
    recipe = write_recipe(
        tmp_path / "d.yaml", tiny_checkpoint, tiny_data, steps + "  - export: {}\n"
    )
    ctx = build_context(load_recipe(recipe)[0], tmp_path)
    val_images = ctx.load(ctx.data.split("val"))[1]  # held out: finetune reads train only
    prune, finetune = load_recipe(recipe)[0].steps[:2]
    STEPS["prune"].apply(prune.config, ctx)
    before = agreement_with_teacher(ctx.model, ctx.reference, val_images)
    STEPS["finetune"].apply(finetune.config, ctx)
    after = agreement_with_teacher(ctx.model, ctx.reference, val_images)
    assert after["kl"] < 0.8 * before["kl"]


def test_bn_recalibration_recentres_the_layers_pruning_shifted(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    import torch
    from torch.optim.swa_utils import update_bn

    # a network whose BN statistics are exactly those of the train frames (as a trained one's
    # are) and whose channels all carry signal (random weights: pruning removes real mean)
    _, images, _ = load_frames(scan_kamino(tiny_data).split("train"), TINY_INPUT)
    x = torch.from_numpy(normalise_batch(images))
    torch.manual_seed(0)
    teacher = build("CM3", input_size=TINY_INPUT)
    update_bn([x], teacher)
    checkpoint = save_checkpoint(teacher.eval(), tmp_path / "teacher.safetensors")
    steps = "  - prune: {ratio: 0.5}\n  - finetune: {steps: 1, lr: 1.0e-9, val: null}\n"
    recipe = write_recipe(tmp_path / "bn.yaml", checkpoint, tiny_data, steps + "  - export: {}\n")
    ctx = build_context(load_recipe(recipe)[0], tmp_path)
    prune, finetune = load_recipe(recipe)[0].steps[:2]
    STEPS["prune"].apply(prune.config, ctx)
    # block 15's projection reads the expansion channels pruning removed: its pre-activation
    # mean moved, and its BN still subtracts the old one
    norm = dict(ctx.model.named_modules())["backbone.blocks.15.conv.2.1"]
    seen = []
    hook = norm.register_forward_hook(lambda m, i, out: seen.append(out.mean((0, 2, 3))))

    def offset() -> float:
        seen.clear()
        with torch.no_grad():
            ctx.model.eval().logits(x)
        return float((seen[0] - norm.bias.detach()).abs().mean())

    before = offset()
    still = {"flip": False, "scale": (1.0, 1.0), "crop": None, "brightness": 0, "contrast": 0}
    augment = AugmentConfig.model_validate({**still, "noise": 0})
    # one batch of every train frame: the re-estimated statistics are exactly those frames'
    options = finetune.config.model_copy(update={"recalibrate_bn": 1, "batch_size": len(images)})
    recalibrate_batchnorm(ctx.model, images, augment, options, seed=0)
    after = offset()
    hook.remove()
    assert after < 0.3 * before


@pytest.mark.parametrize(
    ("steps", "message"),
    [
        ("  - prune: {ratio: 1.0}\n  - export: {}\n", "steps.0.prune.ratio: Value error, must be"),
        ("  - prune: {ratio: 0}\n  - export: {}\n", "steps.0.prune.ratio: Value error, must be"),
        (
            "  - prune: {ratio: {expansion: 0.3, head: 0.2}}\n  - export: {}\n",
            "unknown group 'head'",
        ),
        (
            "  - prune: {ratio: 0.3, protect: ['backbone.block.16*']}\n  - export: {}\n",
            "prune.protect: 'backbone.block.16*' matches no layer",
        ),
        (
            "  - export: {}\n  - prune: {ratio: 0.3}\n",
            "steps.1: 'prune' works on the PyTorch model and must come before 'export'",
        ),
        (
            "  - remove: {softmax: argmax}\n  - finetune: {}\n  - export: {}\n",
            "steps.1: 'finetune' needs a lossy step before it",
        ),
        (
            "  - prune: {ratio: 0.3}\n  - finetune: {epochs: 1, steps: 3}\n  - export: {}\n",
            "give one of epochs, steps or cpu_minutes",
        ),
    ],
)
def test_bad_pruning_options_fail_with_one_line(
    tiny_checkpoint: Path,
    tiny_data: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    steps: str,
    message: str,
) -> None:
    recipe = write_recipe(tmp_path / "bad.yaml", tiny_checkpoint, tiny_data, steps)
    with pytest.raises(SystemExit) as exc:
        main([str(recipe), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"error: {recipe}: " in err and message in err, err
    assert "Traceback" not in err and sum(ln.startswith("error:") for ln in err.splitlines()) == 1
    assert not (tmp_path / "out" / "bad").exists()


def test_pruning_benchmark_runs_at_tiny_size(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    import os
    import subprocess
    import sys

    refit = "protect: ['backbone.blocks.16*'], reconstruct: {frames: 4, held_out: 2}"
    steps = PRUNED.replace("protect: ['backbone.blocks.16*']", refit)
    recipe = write_recipe(tmp_path / "sweep.yaml", tiny_checkpoint, tiny_data, steps)
    plot = tmp_path / "sweep.png"
    repo = Path(__file__).parents[1]
    done = subprocess.run(
        [
            sys.executable,
            str(repo / "benchmarks" / "pruning.py"),
            str(recipe),
            "--ratios",
            "0.3,0.5",
            "--importance",
            "l1",
            "--iterations",
            "2",
            "--threads",
            "1",
            "--plot",
            str(plot),
            "--reconstruct",
            "--peer",
            "0.6",
            "--finetunes",
            json.dumps([{}, {"lr": 0.003, "steps": 3}]),
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "CMSNET_QUIET": "1"},
        check=True,
        # a tiny recipe's ratios pruned, tuned and timed: about 17 s on two loaded cores; room
        # for a slower CI machine, and still under pytest's 900 s limit
        timeout=300,
    )
    rows = [ln for ln in done.stdout.splitlines() if ln.startswith("| 0")]
    tunes = ("no", "recipe", "lr 0.003, steps 3")
    assert [r.split(" | ")[:5] for r in rows] == [
        ["| 0", "–", "–", "–", "–"],
        *(
            [f"| {ratio}", "l1", refit, tune, steps]
            for ratio in ("0.3", "0.5")
            for refit in ("no", "yes")
            for tune, steps in zip(tunes, ("–", "2", "3"), strict=True)
        ),
    ]
    # every fine-tune of one pruned network starts from its weights, not from the one before it
    starts = [r.split(" | ")[5].split(" → ")[0] for r in rows[1:]]
    assert all(starts[i + 1] == starts[i + 2] != "–" for i in range(0, len(starts), 3)), starts
    shares = [float(r.split(" | ")[7]) for r in rows]  # conv MACs % of the unpruned export
    # the columns to choose by come from the val split, the others from the eval split
    val_frames = len(scan_kamino(tiny_data).split("val"))
    assert f"choose on the {val_frames} frames of split val, read the" in done.stdout
    assert "of split test;" in done.stdout
    cells = [r.split(" | ") for r in rows]
    chosen = [float(c[8].split()[0]) for c in cells]  # val pixel agreement with the unpruned
    assert chosen[0] == 100.0 and all(0 <= a <= 100 for a in chosen)
    # each row's agreement minus the first fine-tune's (its own row: none), on val and on test,
    # resampled together: the point is the difference of the two rows' own figures
    baseline = next(i for i, c in enumerate(cells) if c[3] not in ("–", "no"))
    for agreement, versus in ((8, 9), (15, 16)):
        assert cells[baseline][versus] == "–"
        base = float(cells[baseline][agreement].split()[0])
        for c in cells[:baseline] + cells[baseline + 1 :]:
            point = float(c[versus].replace("−", "-").split()[0])
            assert point == pytest.approx(float(c[agreement].split()[0]) - base, abs=0.011)
    assert shares[0] == 100.0 and len(set(shares[1:7])) == 1 and len(set(shares[7:])) == 1
    assert 100 > shares[1] > shares[7] > 0  # the refit changes weights, never widths
    # the peer, plain Torch-Pruning at 60 % of the MACs, as it is and with the same fine-tune
    peer = [ln.split(" | ") for ln in done.stdout.splitlines() if ln.startswith("| torch-")]
    assert [r[1:4] for r in peer] == [["group_norm", "no", tune] for tune in tunes]
    assert peer[0][6] == peer[1][6] == peer[2][6] and 55 < float(peer[0][7]) <= 60.0
    assert plot.stat().st_size > 1000


def test_an_interrupted_finetune_resumes_where_it_stopped(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    steps = PRUNED.replace("{steps: 2, batch_size: 2,", "{epochs: 3, batch_size: 2,")
    for name in ("straight", "killed"):
        write_recipe(tmp_path / f"{name}.yaml", tiny_checkpoint, tiny_data, steps)
    out = tmp_path / "out"
    main([str(tmp_path / "straight.yaml"), "--out", str(out)])
    straight = json.loads((out / "straight" / "report.json").read_text())
    tuned = next(s for s in straight["steps"] if s["name"] == "finetune")["checks"]
    per_epoch, calls = tuned["steps"] // 3, []
    real_step = torch.optim.SGD.step

    def interrupted(self, *args, **kwargs):  # Ctrl-C in the second epoch
        calls.append(1)
        if len(calls) == per_epoch + 2:
            raise KeyboardInterrupt
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.SGD, "step", interrupted)
    with pytest.raises(SystemExit) as stopped:
        main([str(tmp_path / "killed.yaml"), "--out", str(out)])
    assert stopped.value.code == 130 and not (out / "killed").exists()
    assert len(list((out / ".killed.resume").glob("finetune-*.pt"))) == 1
    monkeypatch.setattr(torch.optim.SGD, "step", real_step)
    main([str(tmp_path / "killed.yaml"), "--out", str(out)])
    resumed = json.loads((out / "killed" / "report.json").read_text())
    again = next(s for s in resumed["steps"] if s["name"] == "finetune")["checks"]
    assert again["resumed_from_step"] == per_epoch and tuned["resumed_from_step"] == 0
    for a, b in zip(again["val"], tuned["val"], strict=True):  # as if never interrupted
        assert a["kl"] == pytest.approx(b["kl"], rel=1e-4, abs=1e-7)
    assert again["final_loss"] == pytest.approx(tuned["final_loss"], rel=1e-4)
    assert len(again["epoch_seconds"]) == 3 and not (out / ".killed.resume").exists()


def test_a_run_stopped_after_its_finetune_does_not_repeat_it(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Killed in a later step (or failed there: an INT8 budget not met, fixed in the quantize
    options), the rerun keeps the finished fine-tune instead of repeating its last epoch."""
    import dataclasses

    def killed(config: object, ctx: object) -> None:
        raise KeyboardInterrupt

    out = tmp_path / "out"
    recipe = write_recipe(tmp_path / "r.yaml", tiny_checkpoint, tiny_data, PRUNED)
    real = STEPS["fuse_bn"]
    monkeypatch.setitem(STEPS, "fuse_bn", dataclasses.replace(real, apply=killed))
    with pytest.raises(SystemExit) as stopped:
        main([str(recipe), "--out", str(out)])
    assert stopped.value.code == 130 and not (out / "r").exists()
    monkeypatch.setitem(STEPS, "fuse_bn", real)
    main([str(recipe), "--out", str(out)])
    report = json.loads((out / "r" / "report.json").read_text())
    tuned = next(s for s in report["steps"] if s["name"] == "finetune")["checks"]
    assert tuned["resumed_from_step"] == tuned["steps"] == 2
    assert np.isfinite(tuned["final_loss"]) and tuned["final_loss"] > 0
    assert not (out / ".r.resume").exists()


def test_a_diverging_finetune_stops_with_one_clear_error(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    from cmsnet_export.progress import console

    steps = PRUNED.replace("{steps: 2, batch_size: 2,", "{steps: 50, lr: 1.0e+12, batch_size: 2,")
    recipe = write_recipe(tmp_path / "nan.yaml", tiny_checkpoint, tiny_data, steps)
    with console.capture() as captured, pytest.raises(SystemExit) as stopped:
        main([str(recipe), "--out", str(tmp_path / "out")])
    err = captured.get()
    assert stopped.value.code == 2 and f"{recipe}: fine-tune diverged at step " in err
    assert "of 50 (loss nan); lower finetune.lr (now 1000000000000.0)" in err
    assert "Traceback" not in err and not (tmp_path / "out" / "nan").exists()


def test_a_ratio_per_group_prunes_each_group_by_its_own() -> None:
    model = build("CM3", input_size=TINY_INPUT).eval()
    spec = STEPS["prune"]
    ratio = {"expansion": 0.5, "blocks.3": 0.25, "pyramid": 0.25, "projection": 0.0}
    channels = spec.apply(spec.config(ratio=ratio), _Ctx(model)).checks["channels"]  # type: ignore[arg-type]

    def kept(name: str) -> float:
        return channels[name]["after"] / channels[name]["before"]

    expansions = [n for n in channels if n.startswith("backbone.blocks.")]
    assert len(expansions) == 16
    for name in expansions:
        share = 0.25 if name.startswith("backbone.blocks.3.") else 0.5
        assert 1 - share - 8 / channels[name]["before"] <= kept(name) <= 1 - share, name
    pyramid = [n for n in channels if n.startswith("pyramid.")]
    assert pyramid and all(0.75 - 8 / channels[n]["before"] <= kept(n) <= 0.75 for n in pyramid)
    projection = [n for n in channels if n.startswith("projection")]
    assert projection and all(kept(n) == 1.0 for n in projection)


def test_a_diverging_finetune_with_keep_best_keeps_the_weights_it_started_from(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """Diverged at its second step, keep_best goes on with the epoch closest to the teacher,
    here epoch 0: the artefact holds exactly the weights of the same prune without training."""
    diverging = PRUNED.replace(
        "{steps: 2, batch_size: 2,", "{steps: 50, lr: 1.0e+12, keep_best: true, batch_size: 2,"
    )
    untrained = "\n".join(ln for ln in PRUNED.splitlines() if "finetune" not in ln) + "\n"
    out = tmp_path / "out"
    for name, steps in (("diverged", diverging), ("untrained", untrained)):
        main([str(write_recipe(tmp_path / f"{name}.yaml", tiny_checkpoint, tiny_data, steps)),
              "--out", str(out)])  # fmt: skip
    report = json.loads((out / "diverged" / "report.json").read_text())
    tuned = next(s for s in report["steps"] if s["name"] == "finetune")["checks"]
    assert tuned["diverged_at_step"] is not None and tuned["diverged_at_step"] < 50
    assert tuned["kept_epoch"] == 0 and [r["epoch"] for r in tuned["val"]] == [0]
    assert any("the epoch closest to the teacher on val was kept" in n for n in report["notes"])
    weights = [
        {i.name: numpy_helper.to_array(i) for i in onnx.load(str(out / n / "model.onnx")).graph.initializer}
        for n in ("diverged", "untrained")
    ]  # fmt: skip
    assert weights[0].keys() == weights[1].keys()
    for name, value in weights[0].items():
        np.testing.assert_array_equal(value, weights[1][name], err_msg=name)


def _kl_per_frame(teacher: np.ndarray, student: np.ndarray) -> float:
    """Mean over frames of the mean per-pixel KL(teacher ‖ student) at T = 1, in NumPy: the
    test's own measure of how close a written file is to its teacher."""

    def log_softmax(z: np.ndarray) -> np.ndarray:
        z = z.astype(np.float64) - z.max(axis=1, keepdims=True)
        return z - np.log(np.exp(z).sum(axis=1, keepdims=True))

    t, s = log_softmax(teacher), log_softmax(student)
    return float((np.exp(t) * (t - s)).sum(axis=1).mean(axis=(1, 2)).mean())


def test_keep_best_ships_the_epoch_of_lowest_val_kl(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """Three one-step epochs at an lr where val KL falls, then rises again (the last epoch is
    not the best): the written file, scored here on the report's val frames against the
    teacher, is as close to it as the reported kept epoch, and that epoch is the argmin."""
    from cmsnet_export.checkpoint import load_checkpoint

    steps = (
        "  - remove: {softmax: logits, final_upsample: low_res, dropout: true}\n"
        "  - prune: {ratio: 0.3, importance: bn_scale}\n"
        "  - finetune: {epochs: 3, lr: 0.0005, keep_best: true, batch_size: 2, crop: null, "
        "frames: {count: 2}, val: {split: val, count: 2}}\n"
        "  - export: {opset: 17}\n"
    )
    main([str(write_recipe(tmp_path / "best.yaml", tiny_checkpoint, tiny_data, steps)),
          "--out", str(tmp_path / "out")])  # fmt: skip
    folder = tmp_path / "out" / "best"
    report = json.loads((folder / "report.json").read_text())
    tuned = next(s for s in report["steps"] if s["name"] == "finetune")["checks"]
    kl = [row["kl"] for row in tuned["val"]]
    assert [row["epoch"] for row in tuned["val"]] == [0, 1, 2, 3]
    best = int(np.argmin(kl))
    # the setup must hold a worse epoch after the best, better than epoch 0, or no bug shows
    assert 0 < best < 3 and kl[best] < kl[3] < kl[0], kl
    assert tuned["kept_epoch"] == best
    by_rel = {f.rel: f for f in scan_kamino(tiny_data).split("val")}
    _, images, _ = load_frames([by_rel[rel] for rel in tuned["val_frames"]], TINY_INPUT)
    x = normalise_batch(images)
    with torch.no_grad():
        teacher = load_checkpoint(tiny_checkpoint).model.eval().logits(torch.from_numpy(x))
    session = ort.InferenceSession(str(folder / "model.onnx"), providers=["CPUExecutionProvider"])
    written = np.concatenate([session.run(None, {"image": x[i : i + 1]})[0] for i in range(len(x))])
    assert written.shape == teacher.shape
    assert _kl_per_frame(teacher.numpy(), written) == pytest.approx(kl[best], rel=1e-4, abs=1e-6)


def _finetuned(
    recipe: Path, tmp_path: Path, teacher_seed: int | None, blank_labels: bool
) -> dict[str, np.ndarray]:
    """The pruned network after the recipe's 2-step fine-tune, with another (random) teacher
    or with every ground-truth label set to background: what each changes tells what the
    loss reads."""
    import torch

    steps = load_recipe(recipe)[0].steps
    ctx = build_context(load_recipe(recipe)[0], tmp_path)
    if teacher_seed is not None:
        torch.manual_seed(teacher_seed)
        ctx.reference = build("CM3", input_size=TINY_INPUT).eval()
    if blank_labels:
        load = ctx.load

        def background_only(frames):  # type: ignore[no-untyped-def]
            kept, images, labels = load(frames)
            return kept, images, np.zeros_like(labels)

        ctx.load = background_only
    STEPS["prune"].apply(steps[0].config, ctx)
    STEPS["finetune"].apply(steps[1].config, ctx)
    return {k: v.detach().numpy().copy() for k, v in ctx.model.state_dict().items()}


@pytest.mark.parametrize(
    ("options", "reads_teacher", "reads_labels"),
    [
        ("targets: distill", True, False),
        ("targets: distill, alpha: 0.5", True, True),
        ("targets: labels", False, True),
    ],
)
def test_the_finetune_loss_reads_what_its_targets_and_alpha_say(
    options: str,
    reads_teacher: bool,
    reads_labels: bool,
    tiny_checkpoint: Path,
    tiny_data: Path,
    tmp_path: Path,
) -> None:
    steps = (
        "  - prune: {ratio: 0.5}\n"
        f"  - finetune: {{steps: 2, batch_size: 2, crop: null, val: null, lr: 0.05, {options}}}\n"
        "  - export: {}\n"
    )
    recipe = write_recipe(tmp_path / "t.yaml", tiny_checkpoint, tiny_data, steps)
    base = _finetuned(recipe, tmp_path, None, False)

    def changed(other: dict[str, np.ndarray]) -> bool:
        return any(not np.array_equal(base[k], other[k]) for k in base)

    assert changed(_finetuned(recipe, tmp_path, 7, False)) is reads_teacher
    assert changed(_finetuned(recipe, tmp_path, None, True)) is reads_labels


def _conv_outputs(model: object, names: list[str], x: torch.Tensor) -> dict[str, torch.Tensor]:
    """Each named conv's full output map on ``x`` (no sampling): the check's own computation."""
    modules = dict(model.named_modules())  # type: ignore[attr-defined]
    seen: dict[str, torch.Tensor] = {}
    handles = [
        modules[n].register_forward_hook(lambda _m, _a, out, n=n: seen.__setitem__(n, out))
        for n in names
    ]
    with torch.inference_mode():
        model(x)  # type: ignore[operator]
    for handle in handles:
        handle.remove()
    return seen


def _remove_then_prune(
    checkpoint: Path, data: Path, tmp_path: Path, steps: str
) -> tuple[Any, Callable[[], dict]]:
    """A context for ``steps`` (remove, prune, ...) and a call that runs its first two steps and
    returns the prune step's checks; the caller may change the context in between."""
    recipe, _ = load_recipe(write_recipe(tmp_path / "r.yaml", checkpoint, data, steps))
    ctx = build_context(recipe, tmp_path / "work", log=lambda _: None)

    def run() -> dict:
        return [STEPS[s.name].apply(s.config, ctx) for s in recipe.steps[:2]][-1].checks

    return ctx, run


@pytest.mark.parametrize("reconstruct", [False, True])
def test_reconstruction_refits_the_convs_that_lost_inputs(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, reconstruct: bool
) -> None:
    """The projections after pruned expansions and the conv after the pruned pyramid reproduce
    the unpruned network's outputs far better on frames the refit never saw, by a computation
    here (full maps, not the step's samples); without the refit they do not."""
    option = ", reconstruct: {frames: 8, held_out: 2, positions: 512}" if reconstruct else ""
    steps = (
        f"  - remove: {{softmax: argmax, dropout: true}}\n  - prune: {{ratio: 0.5{option}}}\n"
        "  - export: {opset: 17}\n"
    )
    ctx, prune = _remove_then_prune(tiny_checkpoint, tiny_data, tmp_path, steps)
    unpruned = copy.deepcopy(ctx.model)
    report = prune()
    whole = dict(unpruned.named_modules())
    refit = [n for n, m in ctx.model.named_modules() if isinstance(m, torch.nn.Conv2d)
             and m.kernel_size == (1, 1) and m.groups == 1
             and m.in_channels < whole[n].in_channels
             and m.out_channels == whole[n].out_channels]  # fmt: skip
    assert len(refit) >= 16  # blocks 1–16's projections and what reads the pruned pyramid
    data = scan_kamino(tiny_data)
    held = data.split("val") + data.split("test")  # frames neither the refit nor ranking saw
    _, images, _ = load_frames(held, TINY_INPUT)
    x = torch.from_numpy(normalise_batch(images))
    want, got = _conv_outputs(unpruned, refit, x), _conv_outputs(ctx.model, refit, x)
    errors = {n: float(((want[n] - got[n]) ** 2).sum() / (want[n] ** 2).sum()) for n in refit}
    if not reconstruct:
        assert "reconstruction" not in report
        assert np.median(list(errors.values())) > 0.2, errors  # half the inputs gone: far off
        return
    rows = {r["layer"]: r for r in report["reconstruction"]["layers"]}
    assert sorted(rows) == sorted(refit)
    kept = [n for n in refit if rows[n]["kept"]]
    undone = [n for n in refit if not rows[n]["kept"]]
    refitted = ctx.model
    assert all(
        rows[n]["error_after"] == rows[n]["error_refit"] < rows[n]["error_before"] for n in kept
    )
    assert all(
        rows[n]["error_after"] == rows[n]["error_before"] <= rows[n]["error_refit"] for n in undone
    )
    # at 65×97 the stride-16 maps hold 35 positions a frame: 4 frames give some projections
    # fewer samples than unknowns, and their refit raised the held-out error
    assert len(kept) >= 4 and undone, rows
    unrefit = copy.deepcopy(unpruned)  # the same pruning without the refit, for comparison
    ctx.model = unrefit
    STEPS["prune"].apply(STEPS["prune"].config(ratio=0.5), ctx)
    # an undone layer holds the pruned weights exactly, as the pruning without the refit has them
    for n in undone:
        mine, plain_conv = dict(refitted.named_modules())[n], dict(unrefit.named_modules())[n]
        assert torch.equal(mine.weight, plain_conv.weight)
        assert (mine.bias is None) == (plain_conv.bias is None)
        assert mine.bias is None or torch.equal(mine.bias, plain_conv.bias)
    plain = _conv_outputs(unrefit, refit, x)
    errors_plain = {
        n: float(((want[n] - plain[n]) ** 2).sum() / (want[n] ** 2).sum()) for n in refit
    }
    # on frames neither saw, by this computation: each refit kept reproduces its layer better
    better = [n for n in kept if errors[n] < errors_plain[n]]
    assert len(better) == len(kept), (errors, errors_plain)
    assert np.median([errors[n] for n in kept]) < 0.5 * np.median([errors_plain[n] for n in kept])


def test_searched_ratios_meet_the_mac_target_and_prune_the_insensitive_group_most(
    tiny_data: Path, tmp_path: Path
) -> None:
    """On the shipped, trained CM3 (a briefly trained one is insensitive everywhere), block 3's
    residual branch silenced (its projection's BN scaled to 0): pruning its expansion changes no
    output, so the search prunes it the most; the network as pruned keeps at most the target
    share of conv MACs (counted here on the pruned model), within one candidate step of it."""
    tiny_checkpoint = shipped_cm3_at(TINY_INPUT, tmp_path)
    steps = (
        "  - remove: {softmax: argmax, dropout: true}\n"
        "  - prune: {macs: 0.7, search: {ratios: [0.5, 0.75], frames: 1}}\n"
        "  - export: {opset: 17}\n"
    )
    ctx, prune = _remove_then_prune(tiny_checkpoint, tiny_data, tmp_path, steps)
    bn = dict(ctx.model.named_modules())["backbone.blocks.3.conv.2.1"]
    with torch.no_grad():
        bn.weight.zero_()
        bn.bias.zero_()
    whole = sum(r.macs for r in layer_table(ctx.model, TINY_INPUT))
    before = _out_channels(ctx.model)
    checks = prune()
    search = checks["search"]
    kept = sum(r.macs for r in layer_table(ctx.model, TINY_INPUT)) / whole
    assert kept == pytest.approx(search["macs_share"]) and kept <= 0.7
    assert kept > 0.7 - 0.1  # not far below: the search stops at the cheapest choice that fits
    chosen = search["chosen"]
    assert chosen["blocks.3"] == 0.75 and chosen["blocks.3"] >= max(chosen.values())
    assert len(set(chosen.values())) > 1  # not one ratio everywhere: each by its sensitivity
    assert max(search["sensitivity"]["blocks.3"].values()) < 1e-9
    at_most = {g: rows["0.75"] for g, rows in search["sensitivity"].items()}
    assert at_most["blocks.3"] == min(at_most.values())
    assert sum(v > 1e-6 for v in at_most.values()) >= len(at_most) // 2  # the others matter
    # what was pruned is what the search chose: each group's convs, counted on the network
    after = _out_channels(ctx.model)
    members = {
        "pyramid": [n for n in before if n.startswith("pyramid.branches.")],
        "projection": [n for n in before if n.startswith("projection.")],
    }
    assert all(members.values()) and set(chosen) == {f"blocks.{i}" for i in range(1, 17)} | {
        *members
    }
    for group, ratio in chosen.items():
        for name in members.get(group, [f"backbone.{group}.conv.0.0"]):
            share = after[name] / before[name]
            assert 1 - ratio - 8 / before[name] <= share <= 1 - ratio, (group, ratio, name)
    val = {f.rel for f in scan_kamino(tiny_data).split("val")}
    assert search["frames"] and set(search["frames"]) <= val  # fitted on val only


def _out_channels(model: torch.nn.Module) -> dict[str, int]:
    return {n: m.out_channels for n, m in model.named_modules() if isinstance(m, torch.nn.Conv2d)}


class _SlowBlock:
    """A stand-in ``ConvTimer``: every conv costs its MACs in ns, block 4's 40× that (a block
    whose MACs are slow, as the stride-4 depthwise convs are on a CPU)."""

    def __init__(self) -> None:
        pass

    def network(self, rows: list[Any]) -> float:
        return sum(r.macs * (40 if r.name.startswith("backbone.blocks.4.") else 1) for r in rows)


@pytest.mark.parametrize("price, bound", [("macs", None), ("latency", None), ("latency", 0.5)])
def test_a_search_priced_by_latency_cuts_the_slow_block_and_meets_its_time_bound(
    tiny_data: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    price: str,
    bound: float | None,
) -> None:
    """Priced by MACs the search leaves block 4 (sensitive, few MACs) whole or nearly; priced by
    a timer that finds its convs slow, it cuts block 4 hardest for the same MAC target; with a
    time bound the network as pruned keeps at most that share of the time (recomputed here from
    the pruned model's layers)."""
    from cmsnet_export.steps import prune as prune_step

    monkeypatch.setattr(prune_step, "ConvTimer", _SlowBlock)
    latency = f", latency: {bound}" if bound else ""
    steps = (
        "  - remove: {softmax: argmax, dropout: true}\n"
        f"  - prune: {{macs: 0.8, search: {{ratios: [0.5, 0.75], frames: 1, price: {price}"
        f"{latency}}}}}\n  - export: {{opset: 17}}\n"
    )
    checkpoint = shipped_cm3_at(TINY_INPUT, tmp_path)
    ctx, prune = _remove_then_prune(checkpoint, tiny_data, tmp_path, steps)
    whole = _SlowBlock().network(layer_table(ctx.model, TINY_INPUT))
    search = prune()["search"]
    kept = _SlowBlock().network(layer_table(ctx.model, TINY_INPUT)) / whole
    assert search["price"] == price and search["macs_share"] <= 0.8
    if price == "macs":
        assert search["chosen"]["blocks.4"] < 0.75 and "latency_share" not in search
        assert kept > 0.5  # what the latency bound must force below
        return
    assert search["latency_share"] == pytest.approx(kept)
    if bound is None:
        assert search["chosen"]["blocks.4"] == 0.75
        assert search["macs_share"] > 0.7  # the MAC target binds, not a far larger cut
    else:
        assert kept <= bound and search["target_latency_share"] == bound


def test_the_search_refits_its_candidates_on_refit_frames_and_the_result_on_all(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from cmsnet_export import reconstruction

    steps = (
        "  - remove: {softmax: argmax}\n"
        "  - prune: {macs: 0.7, reconstruct: {frames: 4, held_out: 1, positions: 256}, "
        "search: {ratios: [0.75], frames: 1, refit_frames: 2}}\n  - export: {opset: 17}\n"
    )
    _, prune = _remove_then_prune(tiny_checkpoint, tiny_data, tmp_path, steps)
    captured: list[tuple[str, int]] = []  # (input or output, frames) of every capture pass
    real = reconstruction._capture

    def spy(model, names, batches, what, config):  # type: ignore[no-untyped-def]
        captured.append((what, len(batches)))
        return real(model, names, batches, what, config)

    monkeypatch.setattr(reconstruction, "_capture", spy)
    checks = prune()
    inputs = [n for what, n in captured if what == "input"]
    layers = len(checks["reconstruction"]["layers"])
    final = inputs.index(4)  # the first pass of the final refit: four fit frames, one held out
    searched = inputs[:final]  # every candidate: its fit frames, and the held-out check's one
    assert searched.count(2) == searched.count(1) >= 18 and set(searched) == {1, 2}
    assert sorted(inputs[final:]) == [1] * layers + [4] * layers
    assert len(checks["reconstruction"]["frames"]) == 4


def test_the_search_scores_each_candidate_as_the_step_would_ship_it(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """A candidate's sensitivity is the KL, computed here, of the network the step itself makes
    with that group's ratio, harmful refits undone. Block 12 halved leaves its projection 289
    unknowns per output for 8 × 35 stride-16 samples, so its refit overfits and is undone: a
    search that kept it would score a network the step never ships."""
    reconstruct = "{frames: 8, held_out: 2, positions: 512}"
    steps = (
        "  - remove: {softmax: argmax}\n"
        f"  - prune: {{macs: 0.9, reconstruct: {reconstruct}, "
        "search: {ratios: [0.5], frames: 1}}\n  - export: {opset: 17}\n"
    )
    ctx, prune = _remove_then_prune(tiny_checkpoint, tiny_data, tmp_path, steps)
    unpruned = copy.deepcopy(ctx.model)
    search = prune()["search"]
    ctx.model = alone = copy.deepcopy(unpruned)
    config = STEPS["prune"].config.model_validate(
        {"ratio": {"blocks.12": 0.5}, "reconstruct": yaml.safe_load(reconstruct)}
    )
    rows = STEPS["prune"].apply(config, ctx).checks["reconstruction"]["layers"]
    assert [r["layer"] for r in rows if not r["kept"]] == ["backbone.blocks.12.conv.2.0"]
    val = {f.rel: f for f in scan_kamino(tiny_data).split("val")}
    _, images, _ = load_frames([val[rel] for rel in search["frames"]], TINY_INPUT)
    x = torch.from_numpy(normalise_batch(images))
    with torch.inference_mode():
        p = torch.log_softmax(unpruned.logits(x), dim=1)
        q = torch.log_softmax(alone.logits(x), dim=1)
    kl = float((p.exp() * (p - q)).sum(dim=1).mean())
    assert search["sensitivity"]["blocks.12"]["0.5"] == pytest.approx(kl, rel=1e-4)


def test_a_search_on_the_eval_split_or_past_its_reach_is_refused(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    for search, words in (
        ("{split: test, frames: 1}", "is the eval split"),
        ("{ratios: [0.1], frames: 1}", "out of reach"),
    ):
        steps = (
            f"  - remove: {{softmax: argmax}}\n  - prune: {{macs: 0.3, search: {search}}}\n"
            "  - export: {opset: 17}\n"
        )
        path = write_recipe(tmp_path / "r.yaml", tiny_checkpoint, tiny_data, steps)
        recipe, _ = load_recipe(path)
        ctx = build_context(recipe, tmp_path / "work", log=lambda _: None)
        with pytest.raises(RecipeError, match=words):
            for s in recipe.steps[:2]:
                STEPS[s.name].apply(s.config, ctx)


def test_a_cpu_minute_budget_sets_the_steps_and_resumes_to_the_same_artefact(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each optimizer step costs 0.5 s of a fake CPU clock (1 s after the interruption), the
    first two 4 s more (kernels created) and the 3 the probe times 0.5 s more (a busy moment):
    the budget buys what is left after the first epoch at that epoch's cost a step, the
    warm-up's extra taken off (twice the budget, more than twice the steps), not what the
    probe guessed; a run interrupted mid-way resumes with that count, ending as the
    uninterrupted run did."""
    import time

    cpu, taken, cost = [0.0], [], [0.5]
    real_step = torch.optim.SGD.step

    def costly(self, *args, **kwargs):
        n = len(taken)
        cpu[0] += cost[0] + (4.0 if n < 2 else 0.5 if n < 5 else 0.0)
        taken.append(1)
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(time, "process_time", lambda: cpu[0])
    monkeypatch.setattr(torch.optim.SGD, "step", costly)
    out, runs = tmp_path / "out", {}
    for name, minutes in (("small", 0.3), ("large", 0.6)):
        steps = PRUNED.replace("{steps: 2,", f"{{cpu_minutes: {minutes},")
        main([str(write_recipe(tmp_path / f"{name}.yaml", tiny_checkpoint, tiny_data, steps)),
              "--out", str(out)])  # fmt: skip
        report = json.loads((out / name / "report.json").read_text())
        runs[name] = next(s for s in report["steps"] if s["name"] == "finetune")["checks"]
        assert runs[name]["steps"] == len(taken) and runs[name]["cpu_minutes_budget"] == minutes
        # the first epoch (the val check is free on this clock), less the first two's extra
        # over the probe's 1 s a step
        per_epoch = math.ceil(runs[name]["frames"] / 2)
        first_epoch = 0.5 * per_epoch + 2 * 4.0 + 3 * 0.5
        per_step = (first_epoch - (2 * 4.5 - 2 * 1.0)) / per_epoch
        assert len(taken) == per_epoch + int((minutes * 60 - first_epoch) / per_step)
        assert first_epoch + 0.5 * (len(taken) - per_epoch) <= minutes * 60
        taken.clear()
    assert runs["large"]["steps"] > 2 * runs["small"]["steps"]

    def interrupted(self, *args, **kwargs):  # Ctrl-C in the second epoch
        if len(taken) == per_epoch + 2:
            raise KeyboardInterrupt
        return costly(self, *args, **kwargs)

    steps = PRUNED.replace("{steps: 2,", "{cpu_minutes: 0.6,")
    recipe = write_recipe(tmp_path / "killed.yaml", tiny_checkpoint, tiny_data, steps)
    monkeypatch.setattr(torch.optim.SGD, "step", interrupted)
    with pytest.raises(SystemExit):
        main([str(recipe), "--out", str(out)])
    monkeypatch.setattr(torch.optim.SGD, "step", costly)
    cost[0] = 1.0  # a busier machine now: the step count must not be measured again
    main([str(recipe), "--out", str(out)])
    report = json.loads((out / "killed" / "report.json").read_text())
    again = next(s for s in report["steps"] if s["name"] == "finetune")["checks"]
    assert again["resumed_from_step"] == per_epoch and again["steps"] == runs["large"]["steps"]
    assert again["final_loss"] == pytest.approx(runs["large"]["final_loss"], rel=1e-4)
    for a, b in zip(again["val"], runs["large"]["val"], strict=True):
        assert a["kl"] == pytest.approx(b["kl"], rel=1e-4, abs=1e-7)


def test_warmup_scales_the_first_step_and_clipping_bounds_it(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """One SGD step moves the weights by lr × the gradient (momentum has nothing yet): with
    ``warmup_steps: 4`` by a quarter of the plain step, with ``max_grad_norm: c`` by lr × c in
    global norm (the tiny network's gradient is far larger than c; a large lr keeps the step far above
    fp32's rounding of the weights)."""

    def moved(options: str) -> np.ndarray:
        steps = (
            "  - prune: {ratio: 0.5}\n"
            f"  - finetune: {{steps: 1, batch_size: 2, crop: null, val: null, lr: 5.0{options}}}\n"
            "  - export: {}\n"
        )
        recipe = write_recipe(tmp_path / "t.yaml", tiny_checkpoint, tiny_data, steps)
        ctx = build_context(load_recipe(recipe)[0], tmp_path)
        config = load_recipe(recipe)[0].steps
        STEPS["prune"].apply(config[0].config, ctx)
        before = torch.cat([p.detach().flatten() for p in ctx.model.parameters()])
        STEPS["finetune"].apply(config[1].config, ctx)
        after = torch.cat([p.detach().flatten() for p in ctx.model.parameters()])
        return (after - before).numpy()

    plain, warm = moved(""), moved(", warmup_steps: 4")
    assert np.linalg.norm(plain) > 100 * 5.0 * 1e-4
    # the same direction at a quarter of the length (element-wise, fp32 rounding of w + Δ − w)
    assert np.dot(plain, warm) / np.linalg.norm(plain) / np.linalg.norm(warm) > 0.9999
    assert np.linalg.norm(warm) == pytest.approx(np.linalg.norm(plain) / 4, rel=1e-3)
    assert np.linalg.norm(moved(", max_grad_norm: 1.0e-4")) == pytest.approx(5.0 * 1e-4, rel=1e-3)


def _pruned_for_a_bf16_trial(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, precision: str
) -> tuple[Any, Any]:
    """A tiny CM3 pruned by half, and the config of a 3-step fine-tune of it in ``precision``."""
    steps = (
        "  - prune: {ratio: 0.5}\n"
        "  - finetune: {steps: 3, batch_size: 2, crop: null, val: {split: val, count: 1}, "
        f"lr: 0.01, precision: {precision}}}\n"
        "  - export: {}\n"
    )
    recipe = write_recipe(tmp_path / "t.yaml", tiny_checkpoint, tiny_data, steps)
    ctx = build_context(load_recipe(recipe)[0], tmp_path / precision)
    config = load_recipe(recipe)[0].steps
    STEPS["prune"].apply(config[0].config, ctx)
    return ctx, config[1].config


def test_bf16_trains_student_and_teacher_in_bfloat16_and_hands_back_fp32_weights(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``precision: bf16``: the convs of student and teacher compute in bfloat16 while training
    (seen by hooks of our own; those this CPU's kernels get wrong in fp32, tested below), never
    in the val check; the weights stay FP32, come back in the
    standard layout and move as the FP32 run's do, to bf16's rounding. ``auto`` is bf16 where the
    CPU has it natively, else fp32, and the report says which ran. QAT refuses bf16."""
    import cmsnet_export.finetune as finetune_module

    def tuned(
        precision: str, runs: str | None = None
    ) -> tuple[torch.Tensor, dict[str, set[torch.dtype]]]:
        """The weights' move in 3 steps, and the dtypes the convs computed in meanwhile."""
        ctx, config = _pruned_for_a_bf16_trial(tiny_checkpoint, tiny_data, tmp_path, precision)
        before = torch.cat([p.detach().flatten() for p in ctx.model.parameters()])
        seen: dict[str, set[torch.dtype]] = {"student": set(), "teacher": set()}
        for who, model in (("student", ctx.model), ("teacher", ctx.reference)):
            for m in model.modules():
                if isinstance(m, torch.nn.Conv2d):
                    m.register_forward_hook(lambda _m, _a, out, w=who: seen[w].add(out.dtype))
        ran = STEPS["finetune"].apply(config, ctx).checks["precision"]
        assert ran == (runs or precision)
        params = list(ctx.model.parameters())
        assert all(p.dtype == torch.float32 for p in params)
        assert all(p.is_contiguous() for p in [*params, *ctx.reference.parameters()])
        return torch.cat([p.detach().flatten() for p in params]) - before, seen

    fp32, fp32_seen = tuned("fp32")
    bf16, bf16_seen = tuned("bf16")
    assert fp32_seen == {"student": {torch.float32}, "teacher": {torch.float32}}
    # the val check before and after the epoch runs in FP32, the 3 training steps in bf16
    both = {torch.float32, torch.bfloat16}
    assert bf16_seen == {"student": both, "teacher": both}
    for native in (False, True):
        monkeypatch.setattr(finetune_module, "native_bf16", lambda n=native: n)
        auto, auto_seen = tuned("auto", runs="bf16" if native else "fp32")
        assert auto_seen == (bf16_seen if native else fp32_seen)
        assert torch.equal(auto, bf16 if native else fp32)
    assert not torch.equal(fp32, bf16)
    # the same direction and length to bf16's rounding (measured: cosine 0.997, length 0.99)
    assert float(torch.dot(fp32, bf16) / fp32.norm() / bf16.norm()) > 0.99
    assert float(bf16.norm() / fp32.norm()) == pytest.approx(1.0, abs=0.05)
    with pytest.raises(ValueError, match="precision: QAT"):
        from cmsnet_export.quantization.config import QuantizeConfig

        QuantizeConfig.model_validate({"qat": {"precision": "bf16"}})


class _GarbageGradient(torch.autograd.Function):
    """Identity forward; a backward that returns garbage, as oneDNN's channels-last bf16
    kernel does for a dilated depthwise conv's weight gradient on a Zen 5 (docs/pruning.md)."""

    @staticmethod
    def forward(ctx: Any, weight: torch.Tensor) -> torch.Tensor:
        return weight.view_as(weight)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        return grad * 1e30 + 1e30


def test_bf16_runs_the_convs_whose_bf16_kernels_are_wrong_in_fp32(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With a bf16 kernel planted that gets every dilated conv's weight gradient wrong, the
    check finds exactly those convs (beside any this CPU really gets wrong), they compute in
    fp32 while the rest trains in bf16, the report lists them, and the weights move as the
    fp32 run's do: without the fp32 detour the garbage throws them out to norm inf."""
    from cmsnet_export.bf16_kernels import wrong_bf16_convs

    model = build("CM3", input_size=TINY_INPUT).eval()
    x = torch.randn(2, 3, *TINY_INPUT).contiguous(memory_format=torch.channels_last)
    real = set(wrong_bf16_convs(model, x))
    dilated = {
        n
        for n, m in model.named_modules()
        if isinstance(m, torch.nn.Conv2d) and m.dilation != (1, 1)
    }
    assert dilated  # CM3 is OS16: blocks 14-16 trade their stride for dilation
    conv_forward = torch.nn.Conv2d._conv_forward

    def faulty(self, inputs, weight, bias):  # type: ignore[no-untyped-def]
        if inputs.dtype == torch.bfloat16 and self.dilation != (1, 1):
            weight = _GarbageGradient.apply(weight)
        return conv_forward(self, inputs, weight, bias)

    monkeypatch.setattr(torch.nn.Conv2d, "_conv_forward", faulty)
    assert set(wrong_bf16_convs(model, x)) == dilated | real

    def tuned(precision: str) -> tuple[torch.Tensor, dict[str, Any], dict[str, set[torch.dtype]]]:
        ctx, config = _pruned_for_a_bf16_trial(tiny_checkpoint, tiny_data, tmp_path, precision)
        before = torch.cat([p.detach().flatten() for p in ctx.model.parameters()])
        seen: dict[str, set[torch.dtype]] = {}
        for name, m in ctx.model.named_modules():
            if isinstance(m, torch.nn.Conv2d):
                hook = lambda _m, _a, out, n=name: seen.setdefault(n, set()).add(out.dtype)  # noqa: E731
                m.register_forward_hook(hook)
        checks = STEPS["finetune"].apply(config, ctx).checks
        after = torch.cat([p.detach().flatten() for p in ctx.model.parameters()])
        return after - before, checks, seen

    fp32, _, _ = tuned("fp32")
    bf16, checks, seen = tuned("bf16")
    assert checks["diverged_at_step"] is None
    assert float(torch.dot(fp32, bf16) / fp32.norm() / bf16.norm()) > 0.99
    assert set(checks["bf16_wrong_convs_in_fp32"]) >= dilated
    assert {n for n, dtypes in seen.items() if torch.bfloat16 not in dtypes} == set(
        checks["bf16_wrong_convs_in_fp32"]
    )


def test_feature_distillation_adds_the_block_outputs_distance(tiny_checkpoint: Path) -> None:
    """``features: β`` adds β × the mean over blocks of MSE(student, teacher) / var(teacher) of
    the backbone's block outputs to the KL, computed here with hooks of our own."""
    from cmsnet_export.checkpoint import load_checkpoint
    from cmsnet_export.finetune import FinetuneOptions, _loss

    teacher = load_checkpoint(tiny_checkpoint).model.eval()
    student = copy.deepcopy(teacher)
    spec = STEPS["prune"]
    spec.apply(spec.config(ratio=0.5), _Ctx(student))  # type: ignore[arg-type]
    x = torch.randn(2, 3, *TINY_INPUT)
    y = torch.zeros(2, *TINY_INPUT, dtype=torch.long)

    def blocks(model: object) -> list[torch.Tensor]:
        seen: list[torch.Tensor] = []
        handles = [b.register_forward_hook(lambda _m, _a, out: seen.append(out))
                   for b in model.backbone.blocks]  # type: ignore[attr-defined]  # fmt: skip
        with torch.no_grad():
            model.logits(x)  # type: ignore[attr-defined]
        for h in handles:
            h.remove()
        return seen

    mine, theirs = blocks(student), blocks(teacher)
    assert len(mine) == 17 and all(a.shape == b.shape for a, b in zip(mine, theirs, strict=True))
    distance = np.mean(
        [float(((a - b) ** 2).mean() / b.var()) for a, b in zip(mine, theirs, strict=True)]
    )
    assert distance > 0
    with torch.no_grad():
        plain = float(_loss(FinetuneOptions(), student, teacher, x, y))
        with_features = float(_loss(FinetuneOptions(features=0.5), student, teacher, x, y))
    assert with_features - plain == pytest.approx(0.5 * distance, rel=1e-4)


def test_the_search_refit_and_early_stopping_frames_span_their_split(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """A split lists its conditions and sequences one after another and consecutive frames are
    near duplicates, so the few frames a search, a refit and early stopping are fitted on are
    spread over the split (its first and last frames among them), not its first few frames of one
    scene: the shipped CM3 search once measured every sensitivity on four frames of one day
    sequence, and its refit on sixteen day frames."""
    from cmsnet_export.data.kamino import sequence_of

    steps = (
        "  - remove: {softmax: argmax, dropout: true}\n"
        "  - prune: {macs: 0.8, reconstruct: {frames: 3, held_out: 1, positions: 256}, "
        "search: {ratios: [0.5], frames: 3, split: train}}\n"
        "  - finetune: {steps: 1, batch_size: 2, crop: null, val: {split: train, count: 3}}\n"
        "  - export: {opset: 17}\n"
    )
    recipe, _ = load_recipe(write_recipe(tmp_path / "r.yaml", tiny_checkpoint, tiny_data, steps))
    ctx = build_context(recipe, tmp_path / "work", log=lambda _: None)
    checks = [STEPS[s.name].apply(s.config, ctx).checks for s in recipe.steps[:3]]
    train = [f.rel for f in scan_kamino(tiny_data).split("train")]
    assert len(train) >= 8 and len({sequence_of(f) for f in train}) >= 3  # a split worth spreading
    refit = checks[1]["reconstruction"]
    assert not set(refit["frames"]) & set(refit["held_out"])
    chosen = {
        "search": checks[1]["search"]["frames"],
        "refit": refit["frames"] + refit["held_out"],
        "early stopping": checks[2]["val_frames"],
    }
    for what, frames in chosen.items():
        assert len(set(frames)) == len(frames) and set(frames) <= set(train), what
        assert train[0] in frames and train[-1] in frames, (what, frames)
        assert len({sequence_of(f) for f in frames}) >= 3, (what, frames)


def test_the_search_spends_its_mac_budget(tiny_data: Path, tmp_path: Path) -> None:
    """A price per MAC reaches only the convex hull of each group's (MACs, sensitivity) curve,
    so a bisected price alone can stop well under the target (45 % of CM3's MACs for a target
    of 50 % once). What the search chooses is maximal: pruned here through the step itself,
    lowering any group's ratio to any smaller candidate puts the network over the target."""
    checkpoint = shipped_cm3_at(TINY_INPUT, tmp_path)
    steps = (
        "  - remove: {softmax: argmax, dropout: true}\n"
        "  - prune: {macs: 0.6, search: {ratios: [0.25, 0.5, 0.75], frames: 1}}\n"
        "  - export: {opset: 17}\n"
    )
    recipe, _ = load_recipe(write_recipe(tmp_path / "r.yaml", checkpoint, tiny_data, steps))
    ctx = build_context(recipe, tmp_path / "work", log=lambda _: None)
    remove, prune = recipe.steps[:2]
    STEPS["remove"].apply(remove.config, ctx)
    unpruned = copy.deepcopy(ctx.model)
    whole = sum(r.macs for r in layer_table(unpruned, TINY_INPUT))
    search = STEPS["prune"].apply(prune.config, ctx).checks["search"]
    chosen = search["chosen"]

    def share(ratios: dict[str, float]) -> float:
        ctx.model = copy.deepcopy(unpruned)
        STEPS["prune"].apply(type(prune.config).model_validate({"ratio": ratios}), ctx)
        return sum(r.macs for r in layer_table(ctx.model, TINY_INPUT)) / whole

    assert share(chosen) == pytest.approx(search["macs_share"]) and search["macs_share"] <= 0.6
    lowered = [
        {**chosen, group: lower}
        for group, ratio in chosen.items()
        for lower in (0.0, 0.25, 0.5)
        if lower < ratio
    ]
    assert lowered and all(share(ratios) > 0.6 for ratios in lowered)


def test_cutmix_pastes_a_box_of_another_crop_with_its_labels(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import cmsnet_export.train as train_module

    _, images, labels = load_frames(scan_kamino(tiny_data).split("train")[:4], TINY_INPUT)
    still = {"flip": False, "scale": (1.0, 1.0), "crop": None, "brightness": 0, "contrast": 0}
    plain_cfg = AugmentConfig.model_validate({**still, "noise": 0})
    mixed_cfg = plain_cfg.model_copy(update={"cutmix": 1.0})
    x, y = train_module.augment_batch(images, labels, plain_cfg, np.random.default_rng(5))
    mx, my = train_module.augment_batch(images, labels, mixed_cfg, np.random.default_rng(5))
    assert torch.equal(x, torch.from_numpy(normalise_batch(images)).clamp(-1, 1))
    for i in range(len(x)):
        # what changed is one box, and in it crop i holds another crop's pixels and labels
        changed = (mx[i] != x[i]).any(0) | (my[i] != y[i])
        rows, cols = torch.nonzero(changed.any(1))[:, 0], torch.nonzero(changed.any(0))[:, 0]
        assert len(rows) and len(cols), i  # every crop mixed at share 1
        box = (slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1))
        donors = [
            j
            for j in range(len(x))
            if j != i
            and torch.equal(mx[i][:, box[0], box[1]], x[j][:, box[0], box[1]])
            and torch.equal(my[i][box], y[j][box])
        ]
        assert donors, i
        outside = torch.ones_like(changed)
        outside[box] = False
        assert torch.equal(mx[i][:, outside], x[i][:, outside])
        assert torch.equal(my[i][outside], y[i][outside])
    # through the fine-tune: every training batch is mixed at the recipe's share, the batches
    # that re-estimate BN are not (their statistics are the unmixed frames')
    shares: list[float] = []
    real = train_module.cutmix

    def spy(x, y, share, rng):
        shares.append(share)
        return real(x, y, share, rng)

    monkeypatch.setattr(train_module, "cutmix", spy)
    steps = PRUNED.replace("{steps: 2,", "{steps: 2, cutmix: 0.5, recalibrate_bn: 2,")
    recipe = write_recipe(tmp_path / "mix.yaml", tiny_checkpoint, tiny_data, steps)
    main([str(recipe), "--out", str(tmp_path / "out")])
    assert shares == [0.5, 0.5]
