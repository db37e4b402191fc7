"""RecipeVariants: what the benchmarks build their side-by-side variants with.

A variant must own its model, folder and notes (a later variant built from the same source must
not see an earlier one's BN fusion or files), and all variants are scored against the reference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from conftest import all_zeros_copy, write_recipe

from cmsnet_export.data import normalise_batch
from cmsnet_export.steps import STEPS
from cmsnet_export.variants import RecipeVariants

STEPS_YAML = (
    "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"
)


def batch_norms(model: torch.nn.Module) -> int:
    return sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())


def test_forks_own_their_model_and_folder_and_are_measured_together(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    recipe = write_recipe(tmp_path / "variants.yaml", tiny_checkpoint, tiny_data, STEPS_YAML)
    with RecipeVariants.opened(recipe, None, "cmsnet-test-variants-") as v:
        assert set(v.steps) == {"remove", "fuse_bn", "export"} and len(v.frames) > 0
        ctx = v.fork(v.base, model=v.base.reference)
        assert ctx.model is not v.base.reference and ctx.workdir == v.base.workdir
        ctx.notes.append("only this variant's")
        assert v.base.notes == []
        STEPS["remove"].apply(v.steps["remove"], ctx)
        bn_before = batch_norms(ctx.model)
        path = v.export_fp32(ctx, "exact")
        assert path.parent == v.work / "exact"
        graph = onnx.load(str(path)).graph  # the recipe's exact export: fused, labels out
        assert not any(n.op_type == "BatchNormalization" for n in graph.node)
        assert graph.node[-1].op_type == "ArgMax" and graph.output[0].name == "labels"
        # BN fusion ran on a fork: the source still has every BatchNorm for later steps
        assert bn_before > 0 and batch_norms(ctx.model) == bn_before
        assert batch_norms(v.base.reference) == bn_before
        results, timed = v.measure({"exact": path}, iterations=2, threads=1)
        assert set(results) == set(timed) == {"reference", "exact"}
        assert results["exact"].agreement is not None and results["exact"].agreement > 0.999
        assert timed["exact"]["iterations"] == 2 and timed["reference"]["mean_ms"] > 0
        # the scores on a split of one's choice (the column a row is chosen by) are the same
        # mechanism: every frame of that split, reference first
        val = v.score({"exact": path}, "val", threads=1)
        assert val["reference"].frames == len(v.base.data.split("val"))
        assert val["exact"].agreement is not None and val["exact"].agreement > 0.999
        # a file labelling every pixel 0 agrees with PyTorch where PyTorch labels 0: an exact
        # file's > 0.999 would also hold were a variant scored against itself, this would not
        zeros = all_zeros_copy(path, v.work / "zeros" / "model.onnx")
        lossy = v.score({"zeros": zeros}, "val", threads=1)["zeros"].agreement
        _, images, _ = v.base.load(v.base.data.split("val"))
        with torch.inference_mode():
            logits = v.base.reference.eval()(torch.from_numpy(normalise_batch(images)))
        share = float(np.mean(logits.argmax(1).numpy() == 0))
        assert 0.05 < share < 0.95  # the reference labels more than one class
        assert lossy == pytest.approx(share, abs=1e-12)
    assert not v.work.exists()  # the scratch folder goes with the block
