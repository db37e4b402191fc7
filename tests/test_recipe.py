"""Recipes end to end at a tiny input, each step alone and combined, and recipe validation."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib
import json
import resource
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import TINY_INPUT, write_recipe

from cmsnet_export.checkpoint import load_checkpoint, save_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.errors import RecipeError
from cmsnet_export.models import build, count_macs
from cmsnet_export.recipe import json_schema, load_recipe
from cmsnet_export.report.format import pct_interval
from cmsnet_export.steps import STEPS, fuse_bn, output_stride, remove
from cmsnet_export.steps.base import StepContext

EXACT = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"


def run(recipe: Path, out: Path) -> dict:
    main([str(recipe), "--out", str(out)])
    return json.loads((out / recipe.stem / "report.json").read_text())


def _own_cpu_seconds() -> float:
    """This test process's CPU seconds, all threads and finished children, read here."""
    own, children = (
        resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _burning(work: Callable[..., Any], seconds: float) -> Callable[..., Any]:
    """``work`` after two threads have each burnt ``seconds`` of their own CPU time at once:
    2 × ``seconds`` of CPU in about ``seconds`` of wall time (hashing releases the GIL)."""

    def burn() -> None:
        start, data = time.thread_time(), bytes(1 << 20)
        while time.thread_time() - start < seconds:
            hashlib.sha256(data).digest()

    def burnt(*args: Any, **kwargs: Any) -> Any:
        threads = [threading.Thread(target=burn) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return work(*args, **kwargs)

    return burnt


def test_fp32_recipe_writes_artefact_and_report(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a step and the accuracy phase each burn a known CPU time in two threads, which the
    # report's CPU seconds must count (all threads, not wall time; the phases after the steps too)
    build_module = importlib.import_module("cmsnet_export.pipeline.build")  # not its build()
    fuse = STEPS["fuse_bn"]
    monkeypatch.setitem(
        STEPS, "fuse_bn", dataclasses.replace(fuse, apply=_burning(fuse.apply, 0.5))
    )
    monkeypatch.setattr(
        build_module, "measure_accuracy", _burning(build_module.measure_accuracy, 0.5)
    )
    recipe = write_recipe(tmp_path / "fp32.yaml", tiny_checkpoint, tiny_data, EXACT)
    before = _own_cpu_seconds()
    report = run(recipe, tmp_path / "out")
    spent = _own_cpu_seconds() - before
    folder = tmp_path / "out" / "fp32"
    assert {p.name for p in folder.iterdir()} == {
        "model.onnx", "report.json", "report.md", "report.html"
    }  # fmt: skip
    assert report["artifact"] == "model.onnx" and set(report["files"]) == {"model.onnx"}
    md = (folder / "report.md").read_text()
    assert md.startswith("# fp32 — CM3 → `model.onnx` (fp32)\n")
    iv = report["accuracy"]["intervals"]
    assert (
        f"pixel agreement {pct_interval(report['accuracy']['pixel_agreement'], iv['pixel_agreement'], 3)}"
        in md
    )
    assert report["accuracy"]["pixel_agreement"] == pytest.approx(1.0, abs=1e-4)
    assert abs(report["accuracy"]["miou_drop_pp"]) < 0.05
    assert (
        report["model"]["macs_artifact_torch"]
        == report["model"]["macs_artifact_onnx"]
        == report["model"]["macs"]
    )
    assert report["model"]["params_keras"] // 1000 == 2144
    assert report["model"]["outputs"][0]["shape"] == [1, *TINY_INPUT]
    assert report["speedup"] > 0 and report["latency"]["artifact"]["1"]["iterations"] == 3
    fuse = next(s for s in report["steps"] if s["name"] == "fuse_bn")
    assert fuse["checks"]["max_abs_logit_delta"] < 1e-3
    assert set(report["accuracy"]["artifact"]["per_condition"]) >= {"off-road"}
    for key in (
        "recipe_sha256",
        "artifact_sha256",
        "artifact_bytes",
        "environment",
        "memory",
        "data",
    ):
        assert key in report
    assert "mIoU drop" in (folder / "report.md").read_text()
    # the session's own memory (fresh process) and the whole run's peak, both measured
    memory = report["memory"]
    assert 0 < memory["runtime_mb"] < memory["peak_rss_mb"]
    # the run's CPU seconds are what this process spent on it (all but loading the recipe and
    # writing the report), each step's a share of them, and each step's peak so far rises to
    # the run's peak
    steps = report["steps"]
    fused = next(s for s in steps if s["name"] == "fuse_bn")
    assert fused["cpu_seconds"] >= 1.0  # both threads' 0.5 s
    assert sum(s["cpu_seconds"] for s in steps) + 1.0 <= report["cpu_seconds"] <= spent + 0.05
    peaks = [s["peak_rss_mb"] for s in steps]
    assert peaks == sorted(peaks) and 0 < peaks[-1] <= memory["peak_rss_mb"]
    assert f"{report['cpu_seconds']:.2f} CPU s" in md


def test_a_steps_freed_heap_goes_back_before_the_next_step(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # remove leaves 252 MiB of freed heap between live chunks (glibc keeps it resident), then
    # fuse_bn maps 256 MiB of its own: the run's peak must not hold both
    pinned: list[bytes] = []
    mib = 2**20

    def fragments(work: Callable[..., Any]) -> Callable[..., Any]:
        def apply(*args: Any, **kwargs: Any) -> Any:
            chunks = [b"x" * (64 * 1024) for _ in range(256 * 16)]  # under mmap's threshold
            pinned.extend(chunks[::64])  # 4 MiB among them, alive to the end: the heap cannot
            del chunks  # shrink past them, so 252 MiB of freed chunks stay resident untrimmed
            return work(*args, **kwargs)

        return apply

    def maps(size_mib: int) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        def wrap(work: Callable[..., Any]) -> Callable[..., Any]:
            def apply(*args: Any, **kwargs: Any) -> Any:
                block = np.ones(size_mib * mib, dtype=np.uint8)  # mmapped, touched
                result = work(*args, **kwargs)
                del block
                return result

            return apply

        return wrap

    # export then holds 1 GiB, more than the run's peak so far: the peaks are measured
    for name, wrap in (("remove", fragments), ("fuse_bn", maps(256)), ("export", maps(1024))):
        spec = STEPS[name]
        monkeypatch.setitem(STEPS, name, dataclasses.replace(spec, apply=wrap(spec.apply)))
    report = run(
        write_recipe(tmp_path / "fp32.yaml", tiny_checkpoint, tiny_data, EXACT), tmp_path / "out"
    )
    peak = {s["name"]: s["peak_rss_mb"] for s in report["steps"]}
    assert peak["fuse_bn"] - peak["remove"] < 128, peak  # measured 37 with the trim, 256 without
    assert peak["export"] - peak["fuse_bn"] > 512, peak
    assert report["memory"]["peak_rss_mb"] >= peak["export"]


def test_deployment_io_uint8_in_uint8_labels_low_res(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    steps = (
        "  - remove: {softmax: argmax, final_upsample: low_res}\n"
        "  - export: {input: uint8_nhwc, labels: uint8, dynamic_batch: true}\n"
    )
    report = run(
        write_recipe(tmp_path / "io.yaml", tiny_checkpoint, tiny_data, steps), tmp_path / "out"
    )
    inp, out = report["model"]["inputs"][0], report["model"]["outputs"][0]
    assert inp["dtype"] == "uint8" and inp["shape"] == ["batch", *TINY_INPUT, 3]
    assert out["dtype"] == "uint8" and out["shape"] == ["batch", 5, 7]  # 1/16 of 65×97
    # low-res labels are upsampled (nearest) for scoring: close to the reference (equal only
    # for this briefly trained checkpoint's near-constant labels), and the step says it is lossy
    assert report["accuracy"]["pixel_agreement"] > 0.5
    remove = report["steps"][0]
    assert remove["checks"]["exact"] is False and "lossy" in remove["changed"]


def _ctx(model: torch.nn.Module, frames: int = 2) -> StepContext:
    images = np.random.default_rng(0).integers(0, 255, (frames, *TINY_INPUT, 3), dtype=np.uint8)

    class Data:
        def split(self, name: str) -> list:
            return list(range(frames))

    return StepContext(
        model=model, reference=copy.deepcopy(model), class_names=[], input_size=TINY_INPUT,
        workdir=Path("."), data=Data(), eval_frames=[], load=lambda f: (f, images[: len(f)], None),
    )  # type: ignore[arg-type]  # fmt: skip


def _randomise_bn(model: torch.nn.Module) -> torch.nn.Module:
    gen = torch.Generator().manual_seed(0)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
    return model.eval()


def test_fuse_bn_is_numerically_equal() -> None:
    model = _randomise_bn(build("CM6", input_size=TINY_INPUT))
    x = torch.randn(2, 3, *TINY_INPUT)
    with torch.no_grad():
        before = model.logits(x)
    result = fuse_bn.apply(fuse_bn.FuseBnConfig(check_frames=2), _ctx(model))
    assert result.checks["batchnorm_left"] == 0
    assert result.checks["max_abs_logit_delta"] < 1e-4
    with torch.no_grad():
        torch.testing.assert_close(model.logits(x), before, atol=1e-4, rtol=1e-4)


def test_remove_softmax_keeps_labels_and_drops_lossy_parts() -> None:
    model = _randomise_bn(build("CM4", input_size=TINY_INPUT))
    x = torch.randn(1, 3, *TINY_INPUT)
    with torch.no_grad():
        labels = model(x).argmax(1)
    result = remove.apply(remove.RemoveConfig(softmax="argmax"), _ctx(model))
    assert result.checks["exact"]
    with torch.no_grad():
        assert torch.equal(model(x), labels)
    lossy = remove.RemoveConfig(residual_blocks=[2, 8], pyramid_branches=["pool2"])
    result = remove.apply(lossy, _ctx(model))
    assert not result.checks["exact"] and "block 8" in result.checks["removed"]
    assert isinstance(model.backbone.blocks[8], torch.nn.Identity)
    assert list(model.pyramid.branches) == ["pool1", "pool3", "conv"]
    assert model.projection[0].in_channels == 240
    with torch.no_grad():
        assert model(x).shape == (1, *TINY_INPUT)


def test_remove_refuses_blocks_without_identity_shortcut() -> None:
    with pytest.raises(RecipeError, match="block 6 has no identity shortcut"):
        remove.apply(remove.RemoveConfig(residual_blocks=[6]), _ctx(build("CM3")))
    with pytest.raises(RecipeError, match="unknown branches"):
        remove.apply(remove.RemoveConfig(pyramid_branches=["rate1"]), _ctx(build("CM3")))


def test_output_stride_round_trip_gives_back_the_network() -> None:
    model = _randomise_bn(build("CM2", input_size=TINY_INPUT))
    original = copy.deepcopy(model)
    x = torch.randn(1, 3, *TINY_INPUT)
    output_stride.convert(model, 16)
    assert str(model) == str(_randomise_bn(build("CM5")))  # CM2's layers at OS16 are CM5's
    output_stride.convert(model, 8)
    assert str(model) == str(original)
    with torch.no_grad():
        torch.testing.assert_close(model(x), original(x), atol=0, rtol=0)


def test_cm0_to_os16_is_cm3_shaped(tiny_data: Path, tmp_path: Path) -> None:
    cm0 = _randomise_bn(build("CM0", input_size=TINY_INPUT))
    ckpt = save_checkpoint(cm0, tmp_path / "cm0.safetensors")
    steps = "  - output_stride: {to: 16}\n" + EXACT
    report = run(write_recipe(tmp_path / "os.yaml", ckpt, tiny_data, steps), tmp_path / "out")
    step = report["steps"][0]
    assert step["checks"] == {"from": 8, "to": 16}
    assert report["model"]["macs_artifact_onnx"] == count_macs(build("CM3"), TINY_INPUT)
    assert report["model"]["macs_artifact_onnx"] < report["model"]["macs"] / 2


# --- validation ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (
            "steps:\n  - fuse_bn: {}\n  - export: {opset: 17, simplfy: true}\n",
            "steps.1.export.simplfy: unknown key",
        ),
        ("steps:\n  - fuse_bm: {}\n  - export: {}\n", "steps.0: unknown step 'fuse_bm'"),
        (
            "steps:\n  - export: {}\n  - fuse_bn: {}\n",
            "steps.1: 'fuse_bn' works on the PyTorch model and must come before 'export'",
        ),
        (
            "steps:\n  - quantize: {}\n  - export: {}\n",
            "steps.0: 'quantize' works on the ONNX graph and must come after 'export'",
        ),
        ("steps:\n  - fuse_bn: {}\n", "exactly one 'export' step"),
        (
            "steps:\n  - export: {opset: 9}\n",
            "steps.0.export.opset: 9 is below 13, which only TensorRT 5's legacy graph form",
        ),
        (
            "steps:\n  - export: {}\nreport: {latency: {iterations: 0}}\n",
            "report.latency.iterations",
        ),
        ("steps:\n  - export: {}\nmodle: {}\n", "modle: unknown key"),
        ("steps: [export: {}\n", "malformed YAML: line"),
    ],
)
def test_recipe_errors_name_file_and_key(tmp_path: Path, body: str, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(f"name: bad\nmodel: {{checkpoint: x.safetensors}}\n{body}")
    with pytest.raises(RecipeError) as exc:
        load_recipe(path)
    assert str(path) in str(exc.value)
    assert message in str(exc.value)


def test_cli_reports_missing_checkpoint_without_traceback(
    tmp_path: Path, tiny_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = write_recipe(tmp_path / "r.yaml", tmp_path / "nope.safetensors", tiny_data, EXACT)
    with pytest.raises(SystemExit) as exc:
        main([str(recipe), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "nope.safetensors: checkpoint not found" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "r").exists()


def test_checkpoint_for_another_arrangement_is_refused(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = write_recipe(tmp_path / "r.yaml", tiny_checkpoint, tiny_data, EXACT)
    recipe.write_text(recipe.read_text().replace("model: {", "model: {arrangement: CM0, "))
    with pytest.raises(SystemExit):
        main([str(recipe), "--out", str(tmp_path / "out")])
    assert (
        "checkpoint holds CM3, but the recipe's model.arrangement is CM0" in capsys.readouterr().err
    )


def test_checkpoint_tensors_must_match(tmp_path: Path) -> None:
    from safetensors.torch import load_file, save_file

    path = save_checkpoint(build("CM3", input_size=TINY_INPUT), tmp_path / "m.safetensors")
    tensors = load_file(str(path))
    tensors["classifier.weight"] = torch.zeros(4, 256, 1, 1)
    tensors["classifier.weight"][0, 0] = float("nan")
    save_file(tensors, str(path), metadata={"arrangement": build("CM3").config.model_dump_json()})
    with pytest.raises(Exception, match=r"wrong shapes classifier.weight \(4, 256, 1, 1\)"):
        load_checkpoint(path)


def test_json_schema_lists_every_step() -> None:
    schema = json.dumps(json_schema())
    for step in (
        "remove",
        "fuse_bn",
        "output_stride",
        "prune",
        "finetune",
        "export",
        "quantize",
        "fp16",
    ):
        assert f'"{step}"' in schema


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parents[1] / "recipes").glob("*.yaml")), ids=lambda p: p.stem
)
def test_shipped_recipes_validate(path: Path) -> None:
    recipe, digest = load_recipe(path)
    assert recipe.name == path.stem and len(digest) == 64
    assert recipe.model.checkpoint.name in ("cm3.safetensors", "cm0.safetensors")
    names = [s.name for s in recipe.steps]
    exact_first = names[:2] == ["remove", "fuse_bn"] or names[0] == "output_stride"
    assert exact_first or names[:4] == ["remove", "prune", "finetune", "fuse_bn"]
