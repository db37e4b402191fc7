"""Claims about the shipped, trained CM3 (artifacts/checkpoints/cm3.safetensors), checked on
that network rather than a random or briefly trained one, at half its input size so the module
stays fast: the network is fully convolutional, so its weights run unchanged at 241×385.

The frames are generated with seed 5, which the checkpoint never trained on (it trained on seed 0).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from conftest import shipped_cm3_at, write_recipe

from cmsnet_export.checkpoint import load_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, normalise_batch, scan_kamino
from cmsnet_export.data.synth import generate
from cmsnet_export.robustness import robustness
from cmsnet_export.runtimes import OrtPredictor

HALF = (241, 385)
STEPS = (
    "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"
    "  - fp16: {}\n"
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The shipped CM3 at ``HALF``, its FP32 and FP16 artefacts (one recipe run) and the frames."""
    base = tmp_path_factory.mktemp("trained")
    checkpoint = shipped_cm3_at(HALF, base)
    data = generate(base / "tree", frames=16, seed=5, size=HALF, progress=False)
    main([str(write_recipe(base / "half.yaml", checkpoint, data, STEPS)), "--out", str(base)])
    return {
        "checkpoint": checkpoint,
        "data": data,
        "fp32": base / "half" / "model.onnx",
        "fp16": base / "half" / "model.fp16.onnx",
        "report": base / "half" / "report.json",
    }


def test_robustness_curves_fall_with_severity(trained: dict[str, Path]) -> None:
    # measured here: fog 31.36 → 23.24 → 16.10 → 14.29 → 9.94 % mIoU, noise 31.36 → 23.60 →
    # 22.21 → 20.61 → 18.28 % (5 test frames). Noise is not monotone on every frame set: seed 3
    # (frames resized from 482×770) gave 22.9 % at level 0.75 and 26.7 % at 1, hence the tolerance.
    levels = [0.0, 0.25, 0.5, 0.75, 1.0]
    result = robustness(
        trained["fp32"], trained["checkpoint"], trained["data"], frames=8, levels=levels, threads=1
    )
    for name, rows in result["curves"].items():
        assert [r["level"] for r in rows] == levels, name
        reference = [r["reference_miou"] for r in rows]
        artefact = [r["artifact_miou"] for r in rows]
        assert reference[-1] < reference[0] - 0.05, (name, reference)  # ≥ 5 pp lower
        assert all(b <= a + 0.01 for a, b in itertools.pairwise(reference)), (name, reference)
        assert artefact == pytest.approx(reference, abs=1e-3), name  # an exact FP32 export


def test_fp16_labels_agree_with_fp32_as_the_readme_says(trained: dict[str, Path]) -> None:
    # docs/quantization.md: FP16 agrees with FP32 on 99.99 % of labels. Measured here 99.9906 % (139 of
    # 1,484,560 pixels differ over the 16 frames); ≥ 99.985 % is 99.99 % at the guide's decimals.
    data = scan_kamino(trained["data"])
    _, images, _ = load_frames(data.frames, HALF)
    fp32 = OrtPredictor(trained["fp32"], threads=1)(images)
    fp16 = OrtPredictor(trained["fp16"], threads=1)(images)
    assert fp16.shape == fp32.shape == (16, *HALF)
    assert float(np.mean(fp16 == fp32)) >= 0.99985
    assert len(np.unique(fp32)) >= 4  # a trained network: the agreement is not over one class
    report = json.loads(trained["report"].read_text())
    assert report["precision"] == "fp16"
    # the report's figure (PyTorch FP32 against the FP16 file), recomputed on its eval frames:
    # the checkpoint's labels in torch, the file's in a plain ONNX Runtime session
    by_rel = {f.rel: f for f in data.frames}
    _, images, _ = load_frames([by_rel[rel] for rel in report["data"]["eval_frames"]], HALF)
    x = normalise_batch(images)
    with torch.inference_mode():
        reference = load_checkpoint(trained["checkpoint"]).model.eval()(torch.from_numpy(x))
    session = ort.InferenceSession(str(trained["fp16"]), providers=["CPUExecutionProvider"])
    labels = np.concatenate([session.run(None, {"image": x[i : i + 1]})[0] for i in range(len(x))])
    agreement = float(np.mean(labels.reshape(len(x), *HALF) == reference.argmax(1).numpy()))
    assert report["accuracy"]["pixel_agreement"] == pytest.approx(agreement, abs=1e-9)
    assert agreement >= 0.99985
