"""check (runtimes agree), bench (standalone timing JSON) and robustness (fog/noise curves).

One tiny FP32 artefact is exported once for the module (65×97, static batch 1); everything else
uses it with a few frames and ≤ 5 timing iterations.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from conftest import all_zeros_copy, confusion, mean_iou, write_recipe
from onnx import TensorProto, helper

from cmsnet_export.bench import bench, random_input
from cmsnet_export.check import REFERENCE, agreement_report, check
from cmsnet_export.checkpoint import load_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.data import resolve_data
from cmsnet_export.data.kamino import load_frames, normalise_batch
from cmsnet_export.data.labelme import CLASSES
from cmsnet_export.errors import CmsnetError
from cmsnet_export.pipeline.facts import environment
from cmsnet_export.robustness import fog, noise, robustness
from cmsnet_export.runtimes import OrtPredictor
from cmsnet_export.scoring import evaluate

HAS_OPENVINO = importlib.util.find_spec("openvino") is not None
STEPS = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"


@pytest.fixture(scope="module")
def artefact(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    tmp = tmp_path_factory.mktemp("check")
    main(
        [str(write_recipe(tmp / "art.yaml", tiny_checkpoint, tiny_data, STEPS)), "--out", str(tmp)]
    )
    return tmp / "art" / "model.onnx"


def dynamic_uint8_graph(path: Path) -> Path:
    """A two-node graph with a dynamic batch and uint8 NHWC input (no model needed)."""
    node = helper.make_node("Cast", ["image"], ["as_float"], to=TensorProto.FLOAT)
    mean = helper.make_node("ReduceMean", ["as_float"], ["out"], keepdims=0)
    graph = helper.make_graph(
        [node, mean],
        "g",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, ["batch", 16, 24, 3])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, str(path))
    return path


def test_check_runtimes_agree(artefact: Path, tiny_data: Path) -> None:
    result = check(artefact, tiny_data, frames=2, iterations=2, threads=1)
    runtimes = result["runtimes"]
    assert result["passed"] and not result["failures"]
    # the reference row is the artefact scored on those frames, as eval would score it
    by_rel = {f.rel: f for f in resolve_data(tiny_data).frames}
    frames, images, labels = load_frames([by_rel[r] for r in result["frames"]], (65, 97))
    alone = evaluate({"ort": OrtPredictor(artefact, threads=1)}, frames, images, labels, CLASSES)
    assert runtimes[REFERENCE]["miou"] == pytest.approx(alone["ort"].overall.miou, abs=1e-12)
    assert runtimes[REFERENCE]["latency"]["iterations"] == 2
    assert runtimes[REFERENCE]["runtime"].startswith("onnxruntime ")
    assert len(result["frames"]) == 2 and result["input_size"] == [65, 97]
    test = [f.rel for f in resolve_data(tiny_data).split("test")]
    assert result["frames"] == [test[0], test[-1]]  # spread over the split, not its first scene
    if HAS_OPENVINO:
        ov = runtimes["openvino-cpu"]
        assert ov["agreement"] >= 0.995, ov
        assert ov["runtime"].startswith("openvino ") and ov["latency"]["mean_ms"] > 0
        assert ov["runtime"].endswith("(f32)")  # the artefact as written, not OpenVINO's bf16
    else:
        assert "openvino-cpu" in result["unavailable"]


@pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed (the [openvino] extra)")
def test_check_cli_fails_below_threshold(
    artefact: Path, tiny_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["check", str(artefact), "--data", str(tiny_data), "--frames", "1", "--iterations", "1"]
    main([*args, "--runtime", "openvino-cpu", "--json"])
    measured = json.loads(capsys.readouterr().out)["runtimes"]["openvino-cpu"]["agreement"]
    above = round(measured + 0.01, 4)  # a threshold the second runtime cannot meet
    with pytest.raises(SystemExit) as exc:
        main([*args, "--threshold", str(above), "--runtime", "openvino-cpu"])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert (
        f"check failed: openvino-cpu agrees with onnxruntime-cpu on {100 * measured:.3f} % of "
        f"pixels, below the threshold {100 * above:.3f} %"
    ) in err
    with pytest.raises(SystemExit) as exc:
        main([*args, "--runtime", "onnxruntime-tpu"])
    assert exc.value.code == 2
    assert "unknown runtimes ['onnxruntime-tpu']" in capsys.readouterr().err


class Replay:
    """A predictor that returns the given labels, one frame per call."""

    def __init__(self, name: str, outputs: list[np.ndarray]) -> None:
        self.name, self.outputs = name, list(outputs)

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        return self.outputs.pop(0)[None]


def test_disagreeing_runtime_is_named(tiny_data: Path) -> None:
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 10, (3, 8, 8)).astype(np.uint8)
    ref = [lb.astype(np.int64) for lb in labels]
    broken = [r.copy() for r in ref]
    broken[1][:2] = (broken[1][:2] + 1) % 10  # a quarter of one frame differs
    raws = {
        REFERENCE: [r.astype(np.float32) for r in ref],
        "openvino-cpu": [b.astype(np.float32) for b in broken],
    }
    scored = evaluate(
        {REFERENCE: Replay(REFERENCE, ref), "openvino-cpu": Replay("openvino-cpu", broken)},
        resolve_data(tiny_data).frames[:3],
        np.zeros((3, 8, 8, 3), np.uint8),
        labels,
        CLASSES,
        keep_predictions=3,
        progress=False,
    )
    out, failures = agreement_report(scored, raws, threshold=0.995)
    assert out["openvino-cpu"]["agreement"] == pytest.approx(1 - 16 / 192)
    assert out["openvino-cpu"]["min_frame_agreement"] == pytest.approx(0.75)
    assert out["openvino-cpu"]["max_abs_diff"] >= 1
    assert out[REFERENCE]["miou"] == 1.0 and out["openvino-cpu"]["miou"] < 1.0
    assert failures == [
        "openvino-cpu agrees with onnxruntime-cpu on 91.667 % of pixels, below the threshold "
        "99.500 % (worst frame 75.000 %)"
    ]


def test_bench_json_fields(
    artefact: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "b.json"
    main(["bench", str(artefact), "--iterations", "3", "--warmup", "1", "--threads", "1",
          "--out", str(out)])  # fmt: skip
    result = json.loads(out.read_text())
    assert result["kind"] == "cmsnet-bench"
    report = json.loads((artefact.parent / "report.json").read_text())
    assert result["artifact_sha256"] == report["artifact_sha256"]
    assert set(result["device"]) >= {"cpu", "machine", "hostname", "providers"}
    assert result["device"]["providers"] == ["CPUExecutionProvider"]
    assert result["latency"]["1"]["iterations"] == 3 and result["latency"]["1"]["fps"] > 0
    assert result["input"] == {"name": "image", "dtype": "float32", "shape": [1, 3, 65, 97]}
    # the artefact's own metadata, read by bench itself (it runs without the package)
    description = result["artifact_description"]
    assert description["arrangement"] == "CM3" and description["precision"] == "fp32"
    assert description["input"]["layout"] == "NCHW" and description["input"]["dtype"] == "float32"
    assert "4" not in result["latency"] and "static batch of 1" in result["skipped"]["4"]
    assert "batch 4: not timed: the graph has a static batch of 1" in capsys.readouterr().err
    assert result["date"] and result["threads"] == 1
    # in this long-lived pytest process a new session may reuse freed heap (RSS delta 0.0), so
    # the value itself is checked where bench really runs: a fresh process (next test)
    assert isinstance(result["memory"]["runtime_mb"], float) and result["memory"]["runtime_mb"] >= 0
    # a dynamic-batch uint8 NHWC graph is timed at every batch, on camera-like bytes
    dyn = bench(dynamic_uint8_graph(tmp_path / "dyn.onnx"), iterations=2, warmup=0, threads=1)
    assert "dyn.onnx: no cmsnet-export metadata" in capsys.readouterr().err
    assert dyn["artifact_description"] is None
    assert set(dyn["latency"]) == {"1", "4"} and not dyn["skipped"]
    assert dyn["latency"]["4"]["batch"] == 4 and dyn["input"]["shape"] == ["batch", 16, 24, 3]
    x = random_input(["batch", 16, 24, 3], np.dtype(np.uint8), 4)
    assert x.shape == (4, 16, 24, 3) and x.dtype == np.uint8 and x.max() > 200
    with pytest.raises(CmsnetError, match="not available here"):
        bench(artefact, providers=["CUDAExecutionProvider"], iterations=1)


def test_bench_and_report_describe_the_machine_alike(artefact: Path) -> None:
    """compare reads one vocabulary: a bench run's device and a report's environment agree."""
    device = bench(artefact, iterations=1, warmup=0, batches=[1], threads=1)["device"]
    env = environment(1)
    host = {"cpu", "board", "machine", "hostname", "system", "cores", "python"}
    assert host <= set(device) and host <= set(env) and "host" not in env
    assert {k: env[k] for k in host} == {k: device[k] for k in host}


def test_bench_runs_without_the_package(artefact: Path, tmp_path: Path) -> None:
    """bench.py copied alone to a target runs with numpy + onnxruntime (no torch, no rich)."""
    copy = tmp_path / "bench.py"
    copy.write_text((Path(__file__).parents[1] / "cmsnet_export" / "bench.py").read_text())
    probe = (
        "import sys, runpy; sys.modules['torch'] = None; sys.modules['rich'] = None; "
        f"sys.argv = ['bench.py', {str(artefact)!r}, '--iterations', '2', '--warmup', '0', "
        f"'--batches', '1', '--threads', '1', '--out', {str(tmp_path / 'x.json')!r}]; "
        f"runpy.run_path({str(copy)!r}, run_name='__main__')"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    written = json.loads((tmp_path / "x.json").read_text())
    assert written["latency"]["1"]["iterations"] == 2
    assert written["memory"]["runtime_mb"] > 0  # session loaded and warmed, library excluded


def test_timing_harness_keeps_the_heap_mapped() -> None:
    """After ``keep_heap_mapped`` a freed 64 MiB block comes back without page faults (what makes
    PyTorch's reference time reproducible); with glibc's defaults every reuse faults it in."""
    code = (
        "import resource, sys, numpy as np\n"
        "from cmsnet_export.latency import keep_heap_mapped\n"
        "if sys.argv[1] == 'mapped': assert keep_heap_mapped()\n"
        "faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "a = np.ones(64 << 20, np.uint8); del a\n"
        "before = faults()\n"
        "for _ in range(3): a = np.ones(64 << 20, np.uint8); del a\n"
        "print(faults() - before)\n"
    )
    faults = {
        mode: int(
            subprocess.run(
                [sys.executable, "-c", code, mode],
                check=True,
                capture_output=True,
                text=True,
                timeout=60,
            ).stdout.split()[-1]
        )
        for mode in ("default", "mapped")
    }
    assert faults["default"] >= 30, faults  # ≥ 1 fault per 2 MiB huge page, per reuse
    assert faults["mapped"] * 10 < faults["default"], faults


@pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed (the [openvino] extra)")
def test_bench_openvino(artefact: Path) -> None:
    result = bench(artefact, runtime="openvino", iterations=2, warmup=1, threads=1)
    assert result["artifact_description"]["arrangement"] == "CM3"  # OpenVINO's rt_info
    assert result["runtime"].startswith("openvino ") and result["device"]["providers"] == ["CPU"]
    assert result["runtime"].endswith("(f32)")
    assert result["latency"]["1"]["iterations"] == 2 and "4" in result["skipped"]


def test_impairments() -> None:
    images = np.full((1, 20, 10, 3), 40, dtype=np.uint8)
    assert np.array_equal(fog(images, 0.0), images)
    foggy = fog(images, 1.0)
    assert foggy[0, 0].mean() > 200 > foggy[0, -1].mean() > 40  # far (top) is fogged most
    noisy = noise(images, 1.0, np.random.default_rng(0))
    assert 40 < float(noisy.astype(float).std()) < 70  # 25 % of 255 ≈ 64 before clipping


def test_robustness_curves(
    artefact: Path, tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    out = tmp_path / "rob"
    main(["robustness", str(artefact), "--reference", str(tiny_checkpoint), "--data",
          str(tiny_data), "--frames", "2", "--levels", "0,1", "--out", str(out)])  # fmt: skip
    result = json.loads((out / "robustness.json").read_text())
    assert set(result["curves"]) == {"fog", "noise"} and len(result["frames"]) == 2
    for name, rows in result["curves"].items():
        assert [r["level"] for r in rows] == [0.0, 1.0], name
        clean = rows[0]
        assert clean["drop_pp"] == pytest.approx(0.0, abs=0.05)  # an exact FP32 export
        assert clean["agreement"] == pytest.approx(1.0, abs=1e-3)
    assert result["curves"]["noise"][1]["severity_pct"] == 25.0
    assert result["curves"]["fog"][1]["severity_pct"] == 100.0
    fog_clean, noise_clean = result["curves"]["fog"][0], result["curves"]["noise"][0]
    assert fog_clean["artifact_miou"] == noise_clean["artifact_miou"]  # level 0 scored once
    assert (out / "robustness.png").read_bytes()[:4] == b"\x89PNG"
    html = (out / "robustness.html").read_text()
    assert "<svg" in html and 'src="http' not in html
    with pytest.raises(CmsnetError, match="levels must lie in 0–1"):
        robustness(artefact, tiny_checkpoint, tiny_data, levels=[0, 2])


def test_robustness_scores_a_lossy_artefact_against_the_reference(
    artefact: Path, tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    """On an artefact labelling every pixel 0, one fogged level's drop and agreement are the
    ones computed here (torch and ONNX Runtime on the same fog): an exact export, with drop ≈ 0
    and agreement ≈ 1, could not tell a flipped sign or a self-comparison from the truth."""
    zeros = all_zeros_copy(artefact, tmp_path / "zeros" / "model.onnx")
    level = 1.0
    robustness(zeros, tiny_checkpoint, tiny_data, frames=2, levels=[level], impairments=["fog"],
               out_dir=tmp_path / "rob", threads=1)  # fmt: skip
    result = json.loads((tmp_path / "rob" / "robustness.json").read_text())
    (row,) = result["curves"]["fog"]
    assert row["level"] == level
    by_rel = {f.rel: f for f in resolve_data(tiny_data).frames}
    _, images, truth = load_frames([by_rel[r] for r in result["frames"]], (65, 97))
    x = normalise_batch(fog(images, level))
    with torch.inference_mode():
        reference = load_checkpoint(tiny_checkpoint).model.eval()(torch.from_numpy(x)).argmax(1)
    reference = reference.numpy()
    session = ort.InferenceSession(str(zeros), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    labels = np.concatenate([session.run(None, {name: x[i : i + 1]})[0] for i in range(len(x))])
    assert labels.shape == reference.shape and not labels.any()  # every pixel 0, as built
    share = float(np.mean(labels == reference))
    assert 0.05 < share < 0.95  # the reference is not one class under this fog
    k = len(CLASSES)
    ref_miou = mean_iou(confusion(truth, reference, k))
    art_miou = mean_iou(confusion(truth, labels, k))
    assert row["reference_miou"] == pytest.approx(ref_miou, abs=1e-12)
    assert row["artifact_miou"] == pytest.approx(art_miou, abs=1e-12)
    assert row["drop_pp"] == pytest.approx(100 * (ref_miou - art_miou), abs=1e-9)
    assert row["drop_pp"] > 1  # the lossy file loses accuracy, so the sign is tested
    assert row["agreement"] == pytest.approx(share, abs=1e-12)


def test_runtime_that_cannot_load_the_artefact_fails_the_check(
    artefact: Path, tiny_data: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import cmsnet_export.check as chk

    real = chk.make_predictor

    def make(name: str, path: Path, threads: int, metadata: object = None) -> object:
        if name == "openvino-cpu":
            raise CmsnetError("OpenVINO cannot compile the model: unsupported op", path)
        return real(name, path, threads, metadata)  # type: ignore[arg-type]

    present = dict.fromkeys(chk.RUNTIMES, "not here") | {REFERENCE: None, "openvino-cpu": None}
    monkeypatch.setattr(chk, "available_runtimes", lambda: present)
    monkeypatch.setattr(chk, "make_predictor", make)
    result = chk.check(artefact, tiny_data, frames=1, iterations=1, threads=1)
    assert not result["passed"]
    assert result["runtimes"]["openvino-cpu"] == {
        "error": "OpenVINO cannot compile the model: unsupported op",
        "passed": False,
    }
    assert result["failures"] == [
        "openvino-cpu cannot run the artefact: OpenVINO cannot compile the model: unsupported op"
    ]


def test_bench_refuses_a_graph_that_contradicts_its_metadata(
    artefact: Path, tmp_path: Path
) -> None:
    """An artefact whose metadata says uint8 NHWC but whose graph takes float32 is not timed."""
    from cmsnet_export.artefact_metadata import InputSpec, metadata_of, set_metadata

    model = onnx.load(str(artefact))
    meta = metadata_of(model)
    assert meta is not None
    set_metadata(model, meta.model_copy(update={"input": InputSpec.of("uint8_nhwc")}))
    lying = tmp_path / "lying.onnx"
    onnx.save(model, str(lying))
    with pytest.raises(CmsnetError, match="metadata says the input is uint8 NHWC"):
        bench(lying, iterations=1, warmup=0, threads=1)
