"""The INT8 benchmark's own rows (``--variants``) and the side-by-side timing script, at tiny size."""

from __future__ import annotations

import itertools
import json
import os
import runpy
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from conftest import all_zeros_copy, shipped_cm3_at, write_recipe

from cmsnet_export.cli import main
from cmsnet_export.data import load_frames, normalise_batch, scan_kamino
from cmsnet_export.runtimes import OrtPredictor

REPO = Path(__file__).parents[1]
#: kernels ONNX Runtime's CPU optimiser puts in place of an FP32 graph's nodes (NCHWc layout;
#: at the tiny size one Resize is profiled as "Upsample", the class that implements it)
ORT_FUSED = {"FusedConv", "ReorderInput", "ReorderOutput", "FusedGemm", "Upsample"}
EXACT = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"
#: after a ``python -c`` prelude: the benchmark script given next, run as if started itself
RUN_SCRIPT = (
    "import runpy, sys; sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
)


def _script(name: str, *args: str, prelude: str = "") -> subprocess.CompletedProcess[str]:
    """A benchmark script in its own process; ``prelude``: Python run in that process first."""
    script = str(REPO / "benchmarks" / name)
    command = [sys.executable, "-c", f"{prelude}\n{RUN_SCRIPT}"] if prelude else [sys.executable]
    return subprocess.run(
        [*command, script, *args],
        capture_output=True,
        text=True,
        env={**os.environ, "CMSNET_QUIET": "1"},
        check=False,
        # a benchmark on a tiny recipe: 10–40 s on two loaded cores; room for a slower CI
        # machine, and still under pytest's 900 s limit, so a hang fails here with its name
        timeout=300,
    )


def _keeping_scratch(folder: Path) -> str:
    """A prelude that makes RecipeVariants' scratch folder in ``folder`` and leaves it there:
    the files a benchmark built and scored, for a test to run itself."""
    return (
        "import contextlib, tempfile, types; import cmsnet_export.variants as v\n"
        "v.tempfile = types.SimpleNamespace(TemporaryDirectory=lambda prefix: "
        f"contextlib.nullcontext(tempfile.mkdtemp(prefix=prefix, dir={str(folder)!r})))"
    )


def _labels(path: Path, images: np.ndarray) -> np.ndarray:
    """``path``'s labels for ``images`` in a plain ONNX Runtime session, one frame at a time."""
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name, batch = session.get_inputs()[0].name, normalise_batch(images)
    return np.concatenate(
        [session.run(None, {name: batch[i : i + 1]})[0] for i in range(len(batch))]
    )


def test_quantization_benchmark_builds_the_rows_it_is_given(
    tiny_data: Path, tmp_path: Path
) -> None:
    steps = EXACT + "  - quantize: {calibration: {frames: 4, method: minmax}}\n"
    # the trained CM3 (an untrained network labels every pixel one class, which every variant
    # then matches: the rows could not differ)
    size = (121, 193)
    checkpoint = shipped_cm3_at(size, tmp_path)
    recipe = write_recipe(tmp_path / "q.yaml", checkpoint, tiny_data, steps)
    out, scratch = tmp_path / "rows.json", tmp_path / "scratch"
    scratch.mkdir()
    variants = {"8 frames": {"calibration": {"frames": 8}}, "head int8": {"float_head": False}}
    done = _script(
        "quantization.py", str(recipe), "--variants", json.dumps(variants),
        "--iterations", "2", "--threads", "1", "--json", str(out),
        prelude=_keeping_scratch(scratch),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    rows = json.loads(out.read_text())["rows"]
    assert set(rows) == {"8 frames", "head int8", "fp32"}
    assert "8 calibration frames" not in done.stdout  # the header names the recipe's: 4
    assert "4 calibration frames" in done.stdout
    for key in variants:
        for split in ("val", "test"):
            per_tag = rows[key][split]["agreement_per_condition"]
            assert per_tag and all(0.0 < a <= 1.0 for a in per_tag.values())
        assert rows[key]["ort_ms"] > 0
    # the head quantized: three more int8 nodes, not one conv fewer in float (the stem stays)
    assert rows["head int8"]["convs_in_float"] == rows["8 frames"]["convs_in_float"] - 1
    table = [ln for ln in done.stdout.splitlines() if ln.startswith("| 8 frames |")]
    assert len(table) == 1 and table[0].count("|") == 17  # 16 columns, lowest conditions included
    # each row's agreement minus the first row's, resampled together: its point is the
    # difference of the two rows' agreements, scored apart
    for split in ("val", "test"):
        assert rows["8 frames"][split]["versus_first_pp"] is None
        point, _ = rows["head int8"][split]["versus_first_pp"]
        assert point != 0.0  # the two rows label some pixels differently
        assert point == pytest.approx(
            100
            * (
                rows["head int8"][split]["pixel_agreement"]
                - rows["8 frames"][split]["pixel_agreement"]
            ),
            abs=1e-9,
        )
    # the lossy row's agreement on each split, recomputed: the file it built against the FP32
    # export, both run here on that split's frames (the recipe scores on every test frame)
    (work,) = scratch.iterdir()
    (head_int8,) = (work / "head int8").glob("*.onnx")
    fp32 = work / "fp32" / "model.onnx"
    for split in ("val", "test"):
        _, images, _ = load_frames(scan_kamino(tiny_data).split(split), size)
        agreement = float(np.mean(_labels(head_int8, images) == _labels(fp32, images)))
        assert 0 < agreement < 1  # lossy: a row scored against itself would read 1
        assert rows["head int8"][split]["pixel_agreement"] == pytest.approx(agreement, abs=1e-12)


def _fp32_run(checkpoint: Path, data: Path, folder: Path) -> tuple[Path, Path]:
    """The exact FP32 recipe run into ``folder``: (its recipe, its model.onnx)."""
    recipe = write_recipe(folder / "fp32.yaml", checkpoint, data, EXACT)
    main([str(recipe), "--out", str(folder)])
    return recipe, folder / "fp32" / "model.onnx"


def _logging_runs(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The folder of each file an :class:`OrtPredictor` runs, call by call, in order: what a
    timing loop ran when, which its statistics cannot show."""
    calls: list[str] = []
    init, raw = OrtPredictor.__init__, OrtPredictor.raw

    def logged_init(self: OrtPredictor, path: Path, *args: Any, **kwargs: Any) -> None:
        init(self, path, *args, **kwargs)
        self.logged_as = Path(path).parent.name  # type: ignore[attr-defined]

    def logged_raw(self: OrtPredictor, batch: np.ndarray) -> np.ndarray:
        calls.append(self.logged_as)  # type: ignore[attr-defined]
        return raw(self, batch)

    monkeypatch.setattr(OrtPredictor, "__init__", logged_init)
    monkeypatch.setattr(OrtPredictor, "raw", logged_raw)
    return calls


def test_side_by_side_times_artefacts_in_one_loop(
    tiny_checkpoint: Path,
    tiny_data: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _, first = _fp32_run(tiny_checkpoint, tiny_data, tmp_path)
    twin = tmp_path / "twin" / "model.onnx"
    twin.parent.mkdir()
    shutil.copy(first, twin)
    out = tmp_path / "side.json"
    # in this process, so that every run of either file is logged
    calls, iterations = _logging_runs(monkeypatch), 60
    script = str(REPO / "benchmarks" / "side_by_side.py")
    monkeypatch.setenv("CMSNET_QUIET", "1")
    monkeypatch.setattr(sys, "argv", [
        script, str(first), str(twin), "--iterations", str(iterations), "--threads", "1",
        "--json", str(out), "--profile", "7",
    ])  # fmt: skip
    capsys.readouterr()
    runpy.run_path(script, run_name="__main__")
    stdout = capsys.readouterr().out
    # the files alternate: neither runs half its timed runs in a row, as one of two files timed
    # after the other would
    assert calls.count("fp32") >= iterations and calls.count("twin") >= iterations
    assert max(len(list(run)) for _, run in itertools.groupby(calls)) < iterations // 2
    timed = json.loads(out.read_text())["onnxruntime"]
    assert list(timed) == ["fp32/model.onnx", "twin/model.onnx"]
    assert timed["fp32/model.onnx"]["vs_first"] == 1.0
    ratio = timed["twin/model.onnx"]
    # the ratio comes with its interval from the same loop; how near 1 a file against itself
    # lands depends on the machine's load, a benchmark's matter, not this test's
    low, high = ratio["interval"]
    assert 0 < low <= ratio["vs_first"] <= high
    row = f"| ×{ratio['vs_first']:.2f} [{low:.2f}, {high:.2f}] |"
    (twin_row,) = [ln for ln in stdout.splitlines() if ln.startswith("| twin/model.onnx |")]
    assert twin_row.endswith(row)
    # where the time goes: by the op types ONNX Runtime ran, which for an FP32 file are its own
    # graph's (the same file twice: the same ops); the head's resize and argmax among them
    profile = json.loads(out.read_text())["profile"]
    graph_ops = {n.op_type for n in onnx.load(str(first)).graph.node}
    for name in ("fp32/model.onnx", "twin/model.onnx"):
        assert {"Conv", "Resize", "ArgMax"} <= set(profile[name]) <= graph_ops | ORT_FUSED
        assert all(ms > 0 for ms in profile[name].values())
    assert set(profile["fp32/model.onnx"]) == set(profile["twin/model.onnx"])
    missing = _script("side_by_side.py", str(first), str(tmp_path / "nope.onnx"))
    assert missing.returncode == 2 and "no such file" in missing.stderr
    assert "Traceback" not in missing.stderr


def test_the_channels_last_head_gives_the_files_labels(tiny_data: Path, tmp_path: Path) -> None:
    # the trained CM3 at the tiny frames' own size (at 65×97 it calls every pixel background):
    # its labels vary over a frame, so equal ones mean something
    _, first = _fp32_run(shipped_cm3_at((121, 193), tmp_path), tiny_data, tmp_path)
    copy, out = tmp_path / "nhwc.onnx", tmp_path / "head.json"
    done = _script(
        "head_layout.py", str(first), "--frames", "2", "--iterations", "10", "--threads", "1",
        "--out", str(copy), "--json", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(out.read_text())["labels"]["identical"] == 1.0
    # the copy, read here: the classes reduced last, after a transpose, and the same labels as
    # the file's on inputs of its own (a head that resized the wrong axes could not give them)
    graph = onnx.load(str(copy)).graph
    argmax = [n for n in graph.node if n.op_type == "ArgMax"]
    axis = {a.name: onnx.helper.get_attribute_value(a) for a in argmax[0].attribute}["axis"]
    assert len(argmax) == 1 and axis == 3
    assert any(n.op_type == "Transpose" for n in graph.node)
    sessions = [
        ort.InferenceSession(str(f), providers=["CPUExecutionProvider"]) for f in (first, copy)
    ]
    feed = sessions[0].get_inputs()[0]
    _, images, _ = load_frames(scan_kamino(tiny_data).frames[-3:], tuple(feed.shape[2:]))
    x = normalise_batch(images)[:1]  # a frame the script did not see (it makes its own)
    labels = [s.run(None, {feed.name: x})[0] for s in sessions]
    assert labels[0].shape == labels[1].shape and np.array_equal(labels[0], labels[1])
    assert len(np.unique(labels[0])) > 1  # not a constant image, which any head would match


def test_agreement_scores_finished_files_against_the_recipe_reference(
    tiny_data: Path, tmp_path: Path
) -> None:
    import torch

    from cmsnet_export.checkpoint import load_checkpoint

    # the trained CM3 at the tiny frames' size: its labels vary (an untrained network's are one
    # class, which a file labelling every pixel 0 would match on all of them)
    size = (121, 193)
    checkpoint = shipped_cm3_at(size, tmp_path)
    recipe, exact = _fp32_run(checkpoint, tiny_data, tmp_path)
    all_zeros_copy(exact, tmp_path / "zeros" / "model.onnx")  # labels every pixel 0
    done = _script(
        "agreement.py", str(recipe), str(exact), str(tmp_path / "zeros" / "model.onnx"),
        "--splits", "test", "--threads", "1", "--misses",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    scores, _, where = done.stdout.partition("| artefact | split | misses")
    rows = {
        r.split(" | ")[0][2:]: r.split(" | ") for r in scores.splitlines() if r.startswith("| ")
    }
    missed = {
        r.split(" | ")[0][2:]: r.split(" | ") for r in where.splitlines() if r.startswith("| ")
    }
    # each cell's figure first, its 90 % interval after it where the split has the sequences
    exact_row, zeros_row = rows["fp32/model.onnx"], rows["zeros/model.onnx"]
    assert exact_row[3].startswith("100.00 %") and exact_row[4].startswith("+0.00 pp")
    assert exact_row[7] == "– |"  # the first file is what the others are paired with
    # agreement of all-zero labels: the share of pixels the reference labels 0, computed here
    frames = scan_kamino(tiny_data).split("test")
    _, images, _ = load_frames(frames, size)
    model = load_checkpoint(checkpoint).model.eval()
    with torch.inference_mode():
        labels = model(torch.from_numpy(normalise_batch(images))).argmax(1).numpy()
    assert zeros_row[2] == str(len(frames))
    share = 100 * np.mean(labels == 0)
    assert 5 < share < 95  # a reference of more than one class, so the figures below can fail
    assert float(zeros_row[3].split()[0]) == pytest.approx(share, abs=0.006)
    # against the first file (which agrees on every pixel): the share minus 100 pp
    versus = zeros_row[7].removesuffix(" |").replace("−", "-")
    assert float(versus.split()[0]) == pytest.approx(share - 100, abs=0.006)
    # where the misses are: every pixel the reference does not label 0, so computed here, their
    # share within 3 px of a class boundary of the reference by a disc of offsets
    assert missed["fp32/model.onnx"][2] == "0.00 %"
    zeros = missed["zeros/model.onnx"]
    assert float(zeros[2].split()[0]) == pytest.approx(100 - share, abs=0.006)
    edge = np.zeros(labels.shape, dtype=bool)
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[:, :-1] |= labels[:, 1:] != labels[:, :-1]
    edge[:, :, 1:] |= labels[:, :, 1:] != labels[:, :, :-1]
    edge[:, :, :-1] |= labels[:, :, 1:] != labels[:, :, :-1]
    near = np.zeros_like(edge)
    padded = np.pad(edge, ((0, 0), (3, 3), (3, 3)))
    h, w = labels.shape[1:]
    for dy in range(-3, 4):
        for dx in range(-3, 4):
            if dy * dy + dx * dx <= 9:
                near |= padded[:, 3 + dy : 3 + dy + h, 3 + dx : 3 + dx + w]
    wrong = labels != 0
    assert 0 < (wrong & near).sum() < wrong.sum()  # a figure that can be wrong either way
    at_edge, share_there = zeros[3].split(" (")
    assert float(at_edge.split()[0]) == pytest.approx(
        100 * (wrong & near).sum() / wrong.sum(), abs=0.06
    )
    assert float(share_there.split()[0]) == pytest.approx(100 * near.mean(), abs=0.06)
    commonest = np.bincount(labels[wrong]).argmax()  # the file says 0 wherever it misses
    names = load_checkpoint(checkpoint).class_names
    assert zeros[4].startswith(f"{names[commonest]} → {names[0]} ")
    missing = _script("agreement.py", str(recipe), str(tmp_path / "nope.onnx"))
    assert missing.returncode == 2 and "no such file" in missing.stderr
