"""The layer program (issue 32): traced from torch, run by the interpreter, proven against ONNX,
and its INT8 stand-in rounding exactly the tensors the builder gives ranges to.

Every comparison here is with something the program code does not compute: ONNX Runtime on the
exported file, torch's own forward, or a grid written out in the test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cmsnet_export.checkpoint import load_checkpoint, save_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, normalise_batch, scan_kamino
from cmsnet_export.deploy.program.calibrate import correct_biases, measure_ranges, mse_amax
from cmsnet_export.deploy.program.format import (
    PROGRAM_FILE,
    WEIGHTS_FILE,
    load_program,
    ranged_tensors,
    save_program,
)
from cmsnet_export.deploy.program.interpret import Int8, ProgramModule, run
from cmsnet_export.deploy.program.layers import trace_program
from cmsnet_export.deploy.program.proof import prove_against_onnx
from cmsnet_export.errors import CmsnetError
from cmsnet_export.models import build
from cmsnet_export.runtimes import OrtPredictor
from cmsnet_export.steps.export import torch_export
from cmsnet_export.steps.fuse_bn import fuse_model
from tests.conftest import write_recipe

#: not a multiple of 16 or 8 on either side: TensorFlow's odd pads, SPP's floor windows
SIZE = (67, 99)


def _fused(name: str, seed: int = 0) -> torch.nn.Module:
    """A random network whose BatchNorm statistics are measured on random inputs (as
    ``conftest.sensitive_cm3``), so its activations and labels vary over a frame, fused."""
    torch.manual_seed(seed)
    model = build(name, input_size=SIZE)
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None
            with torch.no_grad():
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    model.train()
    with torch.no_grad():
        for _ in range(2):
            model(torch.rand(2, 3, *SIZE, generator=g) * 2 - 1)
    model.eval()
    fuse_model(model)
    model.output = "argmax"
    return model


def _images(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, 3, *SIZE)).astype(np.float32)


@pytest.mark.parametrize("name", ["CM3", "CM0", "CM4", "CM5", "CM7"])
def test_the_interpreter_computes_the_exported_onnx(name: str, tmp_path: Path) -> None:
    """GPP/SPP/ASPP, OS16/OS8, the shortcut: the program against the legacy-form ONNX file (the
    one TensorRT 5's parser would get) in ONNX Runtime: logits within 1e-4, labels identical."""
    model = _fused(name)
    onnx_path = tmp_path / "model.onnx"
    torch_export(model, torch.zeros(1, 3, *SIZE), onnx_path, 9, "labels", None, legacy=True)
    proof = prove_against_onnx(trace_program(model, SIZE), onnx_path, _images(2), tmp_path)
    assert proof["max_abs_logit_diff"] <= 1e-4
    assert proof["labels_identical"] == 1.0
    assert proof["passed"]


def test_a_wrong_pad_side_is_caught_by_the_proof(tmp_path: Path) -> None:
    """The proof fails on a program whose TensorFlow pads sit on the other side (the slip it is
    there for): a trace that symmetrised them would build another network on the board."""
    model = _fused("CM3")
    onnx_path = tmp_path / "model.onnx"
    torch_export(model, torch.zeros(1, 3, *SIZE), onnx_path, 9, "labels", None, legacy=True)
    program = trace_program(model, SIZE)
    stem = program.layers[1]
    assert stem.kind == "conv" and stem.attrs["stride"] == [2, 2]
    asymmetric = next(
        layer
        for layer in program.layers
        if layer.kind == "conv" and layer.attrs["pre_padding"] != layer.attrs["post_padding"]
    )
    asymmetric.attrs["pre_padding"], asymmetric.attrs["post_padding"] = (
        asymmetric.attrs["post_padding"],
        asymmetric.attrs["pre_padding"],
    )
    proof = prove_against_onnx(program, onnx_path, _images(1), tmp_path)
    assert not proof["passed"]


def test_the_trace_reads_like_tensorrt_layers() -> None:
    """Conv + ReLU6 fused, the shortcut's ReLU after its resize kept as its own layer (TensorRT
    cannot fuse it into a resize), the head pinned to FP32 and nothing else."""
    program = trace_program(_fused("CM7"), SIZE)
    kinds = [layer.kind for layer in program.layers]
    assert kinds[0] == "scale" and kinds[-1] == "topk"
    convs = [layer for layer in program.layers if layer.kind == "conv"]
    assert {c.attrs["activation"] for c in convs} == {"relu6", "relu", "none"}
    stem = convs[0]
    assert stem.attrs["activation"] == "relu6" and stem.inputs == ["normalised"]
    standalone = [layer for layer in program.layers if layer.kind == "activation"]
    assert len(standalone) == 1
    assert program.producer(standalone[0].inputs[0]).kind == "resize"  # type: ignore[union-attr]
    fp32 = [layer.name for layer in program.layers if layer.precision == "fp32"]
    assert fp32 == ["normalised", "classifier", "resize_4", "labels"]
    assert program.producer("logits").name == "resize_4"  # type: ignore[union-attr]
    # every tensor read is made by an earlier layer (or is the input)
    made = {"input"}
    for layer in program.layers:
        assert set(layer.inputs) <= made, layer.name
        made.add(layer.output)


def test_the_interpreter_is_the_torch_network() -> None:
    """FP32 interpreter against the torch model itself (a second, independent reference)."""
    model = _fused("CM4")
    x = _images(2, seed=4)
    model.output = "logits"
    with torch.no_grad():
        expected = model(torch.from_numpy(x)).numpy()
    got = run(trace_program(model, SIZE), x)
    assert np.abs(got["logits"] - expected).max() < 1e-4
    assert (got["labels"] == expected.argmax(axis=1)).all()


def test_the_stand_in_rounds_exactly_the_ranged_tensors() -> None:
    """Every ranged tensor lies on its INT8 grid (amax/127 steps, |q| ≤ 127), no head tensor
    does, and every INT8 conv's weights are max|w|/127 per output channel, rounded half to even:
    each checked against the grid computed here."""
    program = trace_program(_fused("CM3"), SIZE)
    ranged = set(ranged_tensors(program))
    int8 = [layer for layer in program.layers if layer.precision == "int8"]
    assert ranged == {n for layer in int8 for n in [*layer.inputs, layer.output]}
    assert "normalised" in ranged and "input" not in ranged and "logits" not in ranged
    ranges = {name: 2.0 + 0.1 * i for i, name in enumerate(sorted(ranged))}
    module = ProgramModule(program, Int8(ranges))
    with torch.no_grad():
        values = module.tensors(torch.from_numpy(_images(1, 2)), keep=set(program.shapes))
    for name, value in values.items():
        if name == program.labels:
            continue
        q = value.numpy() / (ranges.get(name, 1.0) / 127.0)
        on_grid = np.abs(q - np.round(q)).max() < 1e-3 and np.abs(q).max() <= 127.0 + 1e-3
        assert on_grid == (name in ranged), name
    for index, layer in enumerate(program.layers):
        if layer.kind != "conv":
            continue
        w = program.weight(layer, "kernel")
        stored = getattr(module, f"w{index}_kernel").numpy()
        if layer.precision == "fp32":
            assert np.array_equal(stored, w)
            continue
        step = np.abs(w).reshape(len(w), -1).max(axis=1).reshape(-1, 1, 1, 1) / 127.0
        np.testing.assert_allclose(stored, np.round(w / step) * step, rtol=0, atol=1e-7)


def test_mse_range_is_the_brute_force_optimum() -> None:
    """On a heavy-tailed |x| the MSE range is well below the maximum (a silent fall-back to
    min–max fails) and is the range a brute force over the same bin centres finds best."""
    rng = np.random.default_rng(0)
    values = np.abs(rng.laplace(0, 1, 400_000))
    top = float(values.max())
    hist, _ = np.histogram(values, bins=2048, range=(0, top))
    chosen = mse_amax(hist.astype(np.float64), top)
    centres = (np.arange(2048) + 0.5) * top / 2048
    grid = np.linspace(top / 32, top, 4000)
    errors = [
        (hist * (centres - np.minimum(np.round(centres / (t / 127)), 127) * (t / 127)) ** 2).sum()
        for t in grid
    ]
    best = grid[int(np.argmin(errors))]
    assert chosen < 0.8 * top
    assert abs(chosen - best) <= 4 * top / 2048 + top / 4000


def test_bias_correction_removes_the_weights_mean_shift() -> None:
    """On held-out frames, each INT8 conv with its weights rounded (per tensor) and its float
    input is closer in per-channel mean to the float conv with the corrected bias than without;
    recomputed here with torch's conv, not the interpreter. Skipping the correction fails it."""
    import torch.nn.functional as F

    from cmsnet_export.deploy.program.interpret import quantize_weights

    program = trace_program(_fused("CM3", seed=3), SIZE)
    fit, held = _images(4, seed=5), _images(3, seed=6)
    corrected, shifts = correct_biases(program, fit, "per_tensor")
    convs = [
        layer for layer in program.layers if layer.kind == "conv" and layer.precision == "int8"
    ]
    assert set(shifts) == {layer.name for layer in convs}
    inputs = run(program, held, keep={layer.inputs[0] for layer in convs})
    before, after = [], []
    for layer in convs:
        a = layer.attrs
        (top, left), (bottom, right) = a["pre_padding"], a["post_padding"]
        x = F.pad(torch.from_numpy(inputs[layer.inputs[0]]), (left, right, top, bottom))
        w = torch.from_numpy(np.array(program.weight(layer, "kernel")))
        args = (tuple(a["stride"]), 0, tuple(a["dilation"]), a["groups"])
        exact = F.conv2d(x, w, None, *args).mean(dim=(0, 2, 3))
        rounded = F.conv2d(x, quantize_weights(w, "per_tensor"), None, *args).mean(dim=(0, 2, 3))
        change = torch.from_numpy(
            np.array(corrected.weight(layer, "bias")) - np.array(program.weight(layer, "bias"))
        )
        before.append(float((rounded - exact).abs().mean()))
        after.append(float((rounded + change - exact).abs().mean()))
    assert sum(after) < 0.5 * sum(before)


def test_program_files_round_trip_and_refuse_damage(tmp_path: Path) -> None:
    program = trace_program(_fused("CM3"), SIZE)
    files = save_program(program, tmp_path)
    loaded = load_program(tmp_path)
    assert np.array_equal(loaded.values, program.values)
    assert [layer.name for layer in loaded.layers] == [layer.name for layer in program.layers]
    raw = (tmp_path / WEIGHTS_FILE).read_bytes()
    assert raw[:8] == b"CMSNTRW1" and int.from_bytes(raw[8:16], "little") == program.values.size
    (tmp_path / WEIGHTS_FILE).write_bytes(raw[:-8])
    with pytest.raises(CmsnetError, match=WEIGHTS_FILE):
        load_program(tmp_path)
    (tmp_path / WEIGHTS_FILE).write_bytes(raw)
    doc = json.loads(files["program"].read_text())
    doc["layers"][3]["kind"] = "deconv"
    files["program"].write_text(json.dumps(doc))
    with pytest.raises(CmsnetError, match=r"unknown layer kind.*deconv"):
        load_program(tmp_path / PROGRAM_FILE)


def test_an_unfused_network_is_refused() -> None:
    model = build("CM3", input_size=SIZE).eval()
    with pytest.raises(CmsnetError, match="fuse_bn"):
        trace_program(model, SIZE)


# --- the PX2 recipe end to end at low resolution --------------------------------------------------

PX2_STEPS = (
    "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {}\n"
    "  - quantize: {calibration: {frames: 3, split: train, method: mse}, bias_correction: true}\n"
)


@pytest.fixture(scope="module")
def px2_int8(tmp_path_factory: pytest.TempPathFactory, tiny_data: Path) -> Path:
    from tests.conftest import TINY_INPUT, shipped_cm3_at

    root = tmp_path_factory.mktemp("px2program")
    checkpoint = shipped_cm3_at(TINY_INPUT, root)
    recipe = write_recipe(root / "px2.yaml", checkpoint, tiny_data, PX2_STEPS)
    recipe.write_text(recipe.read_text().replace("steps:", "target: drive-px2-dgpu\nsteps:", 1))
    main([str(recipe), "--out", str(root)])
    return root / "px2"


def test_px2_recipe_writes_the_program_its_ranges_and_the_stand_in(px2_int8: Path) -> None:
    """The report's artefact is the interpreter's INT8: ONNX Runtime's labels of the written
    model.int8.onnx equal the interpreter's run on the written program files and ranges."""
    report = json.loads((px2_int8 / "report.json").read_text())
    assert report["artifact"] == "model.int8.onnx" and report["precision"] == "int8"
    export = next(s for s in report["steps"] if s["name"] == "export")["checks"]
    assert export["layer_program"]["proof"]["passed"]
    assert export["layer_program"]["proof"]["max_abs_logit_diff"] <= 1e-4
    program = load_program(px2_int8)
    assert program.facts["int8"]["bias_correction"] is True
    ranges = {}
    for line in (px2_int8 / "network.ranges").read_text().splitlines():
        name, _, value = line.rpartition(":")
        ranges[name] = float(value)
    assert set(ranges) == set(ranged_tensors(program))
    from cmsnet_export.verify import verification_frames

    _, images, _ = load_frames(
        verification_frames(report, px2_int8)[:2], program.shapes["input"][1:]
    )
    ort = OrtPredictor(px2_int8 / "model.int8.onnx", threads=1)(images)
    ours = run(program, normalise_batch(images), Int8(ranges, "per_channel"))["labels"]
    assert (ort == ours).mean() > 0.9999
    per_tensor = next(s for s in report["steps"] if s["name"] == "quantize")["checks"][
        "layer_program_int8"
    ]["per_tensor_weights"]
    assert 0.5 < per_tensor["pixel_agreement"] <= 1.0
    assert any("per-tensor weights" in note for note in report["notes"])


@pytest.fixture(scope="module")
def px2_sensitive(tmp_path_factory: pytest.TempPathFactory, tiny_data: Path) -> Path:
    """The PX2 recipe on a network whose labels int8 rounding flips (the shipped CM3 at this
    size agrees 100 % per tensor and per channel alike, so it could not tell the two apart)."""
    from tests.conftest import sensitive_cm3

    root = tmp_path_factory.mktemp("px2sensitive")
    checkpoint = save_checkpoint(sensitive_cm3(), root / "cm3.safetensors")
    recipe = write_recipe(root / "px2.yaml", checkpoint, tiny_data, PX2_STEPS)
    recipe.write_text(recipe.read_text().replace("steps:", "target: drive-px2-dgpu\nsteps:", 1))
    main([str(recipe), "--out", str(root)])
    return root / "px2"


def test_the_per_tensor_stand_in_the_report_quotes_is_recomputed(
    px2_sensitive: Path, tiny_data: Path
) -> None:
    """The per-tensor-weights stand-in's agreement in the report, recomputed here: the
    checkpoint's network fused and traced, its biases corrected for per-tensor weights on the
    calibration frames the report names, run with the written ranges on the eval frames,
    against the PyTorch network's labels."""
    report = json.loads((px2_sensitive / "report.json").read_text())
    checks = next(s for s in report["steps"] if s["name"] == "quantize")["checks"]
    per_tensor = checks["layer_program_int8"]["per_tensor_weights"]
    ranges = {}
    for line in (px2_sensitive / "network.ranges").read_text().splitlines():
        name, _, value = line.rpartition(":")
        ranges[name] = float(value)
    by_rel = {f.rel: f for f in scan_kamino(tiny_data).frames}
    size = load_program(px2_sensitive).shapes["input"][1:]
    _, calibration, _ = load_frames([by_rel[r] for r in checks["calibration"]["frames"]], size)
    _, images, _ = load_frames([by_rel[r] for r in report["data"]["eval_frames"]], size)
    network = load_checkpoint(report["model"]["checkpoint"]).model.eval()
    x = normalise_batch(images)
    with torch.inference_mode():
        reference = network(torch.from_numpy(x)).argmax(1).numpy()
    fuse_model(network)
    traced = trace_program(network, size)
    agreement = {}
    for grid in ("per_tensor", "per_channel"):
        corrected, _ = correct_biases(traced, normalise_batch(calibration), grid)
        labels = run(corrected, x, Int8(ranges, grid))["labels"].reshape(reference.shape)
        agreement[grid] = float((labels == reference).mean())
    assert per_tensor["frames"] == len(images)
    assert per_tensor["pixel_agreement"] == pytest.approx(agreement["per_tensor"], abs=1e-6)
    # the two grids label this network differently (measured 67.7 against 60.4 %: random
    # weights, int8 flips many labels either way), so the check tells them apart
    assert abs(agreement["per_tensor"] - agreement["per_channel"]) > 0.01, agreement


def test_measured_ranges_cover_the_calibration_values() -> None:
    """minmax ranges are each tensor's max |x| on the frames (computed here from the torch
    forward of the same tensors); the MSE ranges never exceed them."""
    program = trace_program(_fused("CM3", seed=1), SIZE)
    frames = _images(2, seed=7)
    minmax = measure_ranges(program, frames, "minmax")
    mse = measure_ranges(program, frames, "mse")
    tensors = run(program, frames, keep=set(ranged_tensors(program)))
    for name in ranged_tensors(program):
        assert minmax[name] == pytest.approx(float(np.abs(tensors[name]).max()), rel=1e-6)
        assert 0 < mse[name] <= minmax[name] * (1 + 1e-6)


# --- kit (generated builder) → a board with the stand-in TensorRT → ingest ------------------------

API = Path(__file__).parent / "trt_api"


@pytest.fixture(scope="module")
def fake_board(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """What `make` and run.sh find on a board, here: TensorRT 5.1.5's headers as the declaration
    subset, and libnvinfer/libcudart as tests/trt_api/fake_tensorrt.cpp (no GPU)."""
    import shutil
    import subprocess

    root = tmp_path_factory.mktemp("board")
    lib, cuda = root / "lib", root / "cuda"
    lib.mkdir()
    cuda.mkdir()
    (cuda / "include").symlink_to(API)
    gxx = shutil.which("g++")
    assert gxx, "g++ is needed (CI has it)"
    for command in (
        [
            gxx,
            "-std=c++11",
            "-shared",
            "-fPIC",
            "-I",
            str(API),
            str(API / "fake_tensorrt.cpp"),
            "-o",
            str(lib / "libnvinfer.so"),
        ],
        [gxx, "-shared", "-fPIC", "-x", "c++", "/dev/null", "-o", str(lib / "libcudart.so")],
    ):
        subprocess.run(command, check=True, capture_output=True, timeout=300)
    return {
        "TENSORRT_INCLUDE": str(API),
        "TENSORRT_LIB": str(lib),
        "CUDA_ROOT": str(cuda),
        "LD_LIBRARY_PATH": str(lib),
    }


def _board_run(kit: Path, board: dict[str, str], version: str):  # type: ignore[no-untyped-def]
    import os
    import subprocess

    env = {**os.environ, **board, "TRT_VERSION": version}
    # make + the builder on a tiny network: seconds; 300 s leaves room on a loaded machine
    return subprocess.run(
        ["bash", str(kit / "run.sh")], env=env, capture_output=True, text=True, timeout=300
    )


def test_builder_kit_round_trip(px2_int8: Path, fake_board: dict[str, str], tmp_path: Path) -> None:
    """kit (the layer program + generated builder) → `make` and run.sh against the stand-in
    TensorRT 5.1.5 → ingest: the labels ingest reads are the engine's (the stand-in's engine
    returns each frame's first channel, checked here from the kit's frame bytes), against the
    stand-in artefact's labels the kit carries; the builder's own facts come back."""
    from cmsnet_export.deploy.ingest import ingest
    from cmsnet_export.report.compare import Constraints, compare

    kit = tmp_path / "kit"
    main(
        [
            "kit",
            str(px2_int8),
            "--out",
            str(kit),
            "--tensorrt-version",
            "5.1.5",
            "--frames",
            "2",
            "--iterations",
            "5",
        ]
    )
    manifest = json.loads((kit / "kit.json").read_text())
    assert manifest["builder"] is True and manifest["tensorrt"]["match"] == "major.minor.patch"
    names = {p.name for p in kit.iterdir()}
    assert {"network.json", "network.weights", "network.ranges", "builder.cpp", "Makefile"} <= names
    assert "model.onnx" not in names and "calibration.cache" not in names
    assert (kit / "network.weights").read_bytes() == (px2_int8 / "network.weights").read_bytes()
    result = _board_run(kit, fake_board, "5.1.5")
    assert result.returncode == 0, result.stderr
    assert "compiled against TensorRT 5.1.5" in result.stdout
    record, _ = ingest(kit)
    assert record["kit"]["builder"] is True and record["iterations"] == 5
    h, w = manifest["input"]["labels_shape"]
    same = total = 0
    for frame in manifest["frames"]:
        pixels = np.fromfile(kit / frame["input"], dtype=np.uint8).reshape(3, h, w)
        expected = np.fromfile(kit / frame["expected"], dtype=np.int32).reshape(h, w)
        same += int((pixels[0].astype(np.int32) == expected).sum())
        total += h * w
    assert record["labels"]["agreement"] == pytest.approx(same / total)
    times = [float(t) for t in (kit / "results" / "times_ms.txt").read_text().split()]
    assert record["latency"]["1"]["mean_ms"] == pytest.approx(np.mean(times))
    result = compare([px2_int8, kit / "bench.drive-px2-dgpu.json"], Constraints())
    (row,) = result["rows"]
    assert row["fps_1"] == pytest.approx(record["latency"]["1"]["fps"])
    assert "drive-px2-dgpu" in row["measured_on"]


def test_builder_kit_refuses_another_tensorrt_and_damaged_weights(
    px2_int8: Path, fake_board: dict[str, str], tmp_path: Path
) -> None:
    """A 4.1.2 board with a 5.1.5 kit: run.sh stops before make with one line naming both
    versions; weights changed after the kit was made: ingest refuses them by name."""
    from cmsnet_export.deploy.ingest import ingest
    from cmsnet_export.deploy.kit import make_kit

    kit = tmp_path / "kit"
    make_kit(px2_int8, kit, tensorrt_version="5.1.5", frames=1, iterations=3)
    result = _board_run(kit, fake_board, "4.1.2")
    assert result.returncode == 3
    line = result.stderr.strip()
    assert len(line.splitlines()) == 1 and "4.1.2" in line and "5.1.5" in line
    assert not (kit / "cmsnet_builder").exists()
    assert _board_run(kit, fake_board, "5.1.5").returncode == 0
    raw = bytearray((kit / "network.weights").read_bytes())
    raw[-1] ^= 1
    (kit / "network.weights").write_bytes(bytes(raw))
    with pytest.raises(CmsnetError, match=r"network\.weights"):
        ingest(kit)


def test_a_4x_kit_calibrates_with_tensorrt_on_the_reports_frames(
    px2_int8: Path, tmp_path: Path
) -> None:
    """TensorRT 4.x has no setDynamicRange: its kit carries the report's calibration frames
    (the bytes of those frames, checked here) for the builder's entropy calibrator."""
    from cmsnet_export.data.kamino import load_frames
    from cmsnet_export.deploy.kit import make_kit
    from cmsnet_export.verify import recorded_frames

    kit = tmp_path / "kit"
    manifest = make_kit(px2_int8, kit, tensorrt_version="4.1.2", frames=1, iterations=3)
    report = json.loads((px2_int8 / "report.json").read_text())
    quantize = next(s for s in report["steps"] if s["name"] == "quantize")
    rels = quantize["checks"]["calibration"]["frames"]
    listed = (kit / "calibration.txt").read_text().split()
    assert manifest["calibration_frames"] == len(rels) == len(listed)
    h, w = manifest["input"]["labels_shape"]
    _, images, _ = load_frames(recorded_frames(report, px2_int8, rels), (h, w))
    for path, image in zip(listed, images, strict=True):
        got = np.fromfile(kit / path, dtype=np.uint8).reshape(3, h, w)
        assert np.array_equal(got, image.transpose(2, 0, 1))


@pytest.mark.parametrize(
    "option", ["weight_bits: 7", "adaround: {iterations: 10}", "equalize: true"]
)
def test_px2_int8_refuses_what_the_builder_would_not_do(
    option: str, tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """The builder loads FP32 weights and TensorRT quantizes them: an option that would only
    change the stand-in is one line naming it, before anything runs."""
    from cmsnet_export.errors import RecipeError
    from cmsnet_export.recipe import load_recipe

    steps = PX2_STEPS.replace("bias_correction: true}", f"bias_correction: true, {option}}}")
    recipe = write_recipe(tmp_path / "r.yaml", tiny_checkpoint, tiny_data, steps)
    recipe.write_text(recipe.read_text().replace("steps:", "target: drive-px2-dgpu\nsteps:", 1))
    key = option.split(":")[0]
    with pytest.raises(RecipeError, match=rf"steps\.3\.quantize\.{key}: target drive-px2-dgpu"):
        load_recipe(recipe)
