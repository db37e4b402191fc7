"""A kit for every kind of target, checked against the report it was made from, and what the
latency ingest reports is.

- TensorRT 10 INT8: the Q/DQ artefact itself is deployed, with ``--int8 --fp16``.
- The PX2's integrated GPU in FP16: through the generated C++ builder (the PX2's default) and
  through trtexec (the FP32 graph with ``--fp16``).
- The PX2's discrete GPU in implicit INT8 without its calibration cache: refused through trtexec.
- Latency: each kind of results folder (trtexec 8.6/10's ``--exportTimes``, trtexec 5's log
  lines, the builder's ``times_ms.txt``) hand-written with known per-inference figures; the bench
  JSON's statistics are computed here from exactly the field its ``latency_kind`` names.

Every sha256 and every expected label is recomputed here (hashlib, ONNX Runtime on the frames),
not read back from the kit. A CM3 at 65×97 on the generated tree; the board is
tests/fake_trtexec.py, as in tests/test_targets.py.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from conftest import (
    TINY_INPUT,
    run_kit_sh,
    sensitive_cm3,
    write_builder_results,
    write_recipe,
)

from cmsnet_export.artefact_metadata import prepare_input, read_metadata
from cmsnet_export.checkpoint import save_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.deploy.ingest import ingest
from cmsnet_export.deploy.kit import make_kit
from cmsnet_export.errors import CmsnetError
from cmsnet_export.quantization.tensorrt_standin import stand_in

EXPORT_ONLY = "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {}\n"
RUNS = {
    "trt10": ("tensorrt-10", EXPORT_ONLY + "  - quantize: {calibration: {frames: 2}}\n"),
    "igpu": ("drive-px2-igpu", EXPORT_ONLY + "  - fp16: {}\n"),
    "dgpu": (
        "drive-px2-dgpu",
        EXPORT_ONLY + "  - quantize: {calibration: {frames: 2, split: train}}\n",
    ),
}


@pytest.fixture(scope="module")
def runs(tiny_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """conftest's sensitive CM3 at 65×97 (its labels vary over a frame; the shipped and the
    briefly trained ones label these frames all background) for TensorRT 10 (INT8 Q/DQ), the
    PX2's iGPU (FP16) and dGPU (INT8)."""
    root = tmp_path_factory.mktemp("kinds")
    checkpoint = save_checkpoint(sensitive_cm3(TINY_INPUT), root / "cm3.safetensors")
    out = {}
    for name, (target, steps) in RUNS.items():
        recipe = write_recipe(root / f"{name}.yaml", checkpoint, tiny_data, steps)
        recipe.write_text(recipe.read_text().replace("steps:", f"target: {target}\nsteps:", 1))
        main([str(recipe), "--out", str(root)])
        out[name] = root / name
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _report(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "report.json").read_text())


def _check_files(kit: Path, manifest: dict[str, Any], folder: Path) -> None:
    """Every file kit.json lists has the sha256 recomputed here; one copied from the artefact
    folder is byte for byte the file the report lists there."""
    listed = _report(folder)["files"]
    assert manifest == json.loads((kit / "kit.json").read_text())
    for rel, digest in manifest["files"].items():
        assert _sha256(kit / rel) == digest, rel
        if rel in listed:
            assert digest == _sha256(folder / rel) == listed[rel]["sha256"], rel


def _ort_labels(path: Path, images: np.ndarray, as_engine: bool = False) -> np.ndarray:
    """ONNX Runtime's labels of ``path`` on camera frames, fed as its metadata says, frame by
    frame (the PX2's graphs have a static batch); ``as_engine``: a TensorRT Q/DQ file op by op
    with FP16 where a ``--fp16`` engine stores FP16 (the stand-in, itself checked against NumPy
    in test_tensorrt_standin.py)."""
    metadata = read_metadata(path)
    assert metadata is not None
    options = ort.SessionOptions()
    graph: str | bytes = str(path)
    if as_engine:
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        graph = stand_in(onnx.load(str(path)), fp16=True).SerializeToString()
    session = ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    out = []
    for image in images:
        raw = session.run(None, {name: prepare_input(image[None], metadata.input)})[0]
        labels = raw.argmax(axis=1) if raw.ndim == 4 else raw  # scores, or the ArgMax's labels
        out.append(labels.reshape(image.shape[:2]))
    return np.stack(out).astype(np.int32)


def _frames(manifest: dict[str, Any], data: Path) -> np.ndarray:
    """The kit's verification frames, found by name in the data and loaded here."""
    by_rel = {f.rel: f for f in scan_kamino(data).frames}
    _, images, _ = load_frames([by_rel[f["rel"]] for f in manifest["frames"]], TINY_INPUT)
    return images


def _expected(kit: Path, manifest: dict[str, Any], key: str = "expected") -> np.ndarray:
    return np.stack(
        [np.fromfile(kit / f[key], dtype=np.int32).reshape(TINY_INPUT) for f in manifest["frames"]]
    )


# --- TensorRT 10: the Q/DQ artefact itself, --int8 --fp16 ---------------------------------------


def test_tensorrt10_kit_deploys_the_qdq_artefact_with_int8_and_fp16(
    runs: dict[str, Path], tiny_data: Path, tmp_path: Path
) -> None:
    folder, kit = runs["trt10"], tmp_path / "kit"
    report = _report(folder)
    assert (report["artifact"], report["precision"]) == ("model.int8.onnx", "int8")
    # scored as the engine computes it, and the report says each layer's precision there
    assert "FP16" in report["accuracy"]["artifact_labels"]
    quantize = next(s for s in report["steps"] if s["name"] == "quantize")["checks"]
    precisions = quantize["tensorrt_precisions"]
    assert precisions["build"] == "--int8 --fp16" and precisions["layers_by_precision"]["int8"]
    assert any("Precisions the TensorRT engine runs" in n for n in report["notes"])
    manifest = make_kit(folder, kit, frames=2, iterations=5)
    _check_files(kit, manifest, folder)
    deployed = manifest["deployed"]
    assert deployed["file"] == "model.int8.onnx" and deployed["cache_header"] is None
    assert deployed["sha256"] == _sha256(folder / "model.int8.onnx") == report["artifact_sha256"]
    assert (kit / "model.int8.onnx").read_bytes() == (folder / "model.int8.onnx").read_bytes()
    assert not (kit / "calibration.cache").exists() and "model.onnx" not in manifest["files"]
    assert manifest["flags"] == ["--int8", "--fp16"] and manifest["builder"] is False
    assert manifest["tensorrt"]["generation"] == "10"
    assert (manifest["tensorrt"]["kit_version"], manifest["tensorrt"]["match"]) == (
        "10.3.0",
        "major.minor",
    )
    assert manifest["conformance"] == ["onnx-tensorrt-10"]
    # the inputs are the frames as the artefact takes them; the labels ONNX Runtime's, here
    images = _frames(manifest, tiny_data)
    metadata = read_metadata(folder / "model.int8.onnx")
    assert metadata is not None
    for frame, image in zip(manifest["frames"], images, strict=True):
        x = np.fromfile(kit / frame["input"], dtype=np.float32)
        assert np.array_equal(x, prepare_input(image[None], metadata.input).ravel())
        assert "expected_fp32" not in frame  # the board builds from the artefact itself
    labels = _ort_labels(folder / "model.int8.onnx", images, as_engine=True)
    assert len(np.unique(labels)) >= 2
    # on every frame the engine labels pixels otherwise than ONNX Runtime's fused int8 kernels
    # (measured: 1498 and 1011 of 6305), so a kit holding the latter's labels fails below
    assert (labels != _ort_labels(folder / "model.int8.onnx", images)).any(axis=(1, 2)).all()
    assert np.array_equal(_expected(kit, manifest), labels)
    script, readme = (kit / "run.sh").read_text(), (kit / "README.md").read_text()
    assert "--onnx=model.int8.onnx" in script and "--int8 --fp16" in script
    assert "--calib=" not in script
    assert "trtexec flags: `--int8 --fp16`" in readme and "TensorRT 10.3.0" in readme
    # on the (fake) board: trtexec gets those flags; ingest reads the labels back
    result = run_kit_sh(kit, "10.3.0", "10")
    assert result.returncode == 0, result.stderr
    command = (kit / "results" / "command.txt").read_text()
    assert "--onnx=model.int8.onnx" in command and " --int8 --fp16 " in command
    record, _ = ingest(kit, report=folder)
    assert record["artifact_sha256"] == report["artifact_sha256"]
    assert record["kit"]["flags"] == ["--int8", "--fp16"] and record["calibration"] is None
    assert record["labels"]["agreement"] == 1.0


# --- the PX2's integrated GPU in FP16, both ways -----------------------------------------------


def test_igpu_fp16_kit_through_the_generated_builder(
    runs: dict[str, Path], tiny_data: Path, tmp_path: Path
) -> None:
    """The PX2's default: the layer program and the builder generated for FP16, no ONNX file."""
    folder, kit = runs["igpu"], tmp_path / "kit"
    report = _report(folder)
    assert (report["artifact"], report["precision"]) == ("model.fp16.onnx", "fp16")
    manifest = make_kit(folder, kit, frames=2, iterations=5, via="builder")
    _check_files(kit, manifest, folder)
    assert manifest["builder"] is True and manifest["precision"] == "fp16"
    assert manifest["flags"] == ["--fp16"]  # the target's row; the builder sets FP16 itself
    assert manifest["deployed"]["file"] == "network.weights"
    assert manifest["deployed"]["sha256"] == report["files"]["network.weights"]["sha256"]
    for name in ("network.json", "network.weights"):
        assert (kit / name).read_bytes() == (folder / name).read_bytes()
    names = {p.name for p in kit.iterdir()}
    assert {"builder.cpp", "Makefile", "run.sh", "README.md"} <= names
    assert not names & {"model.onnx", "model.fp16.onnx", "network.ranges", "calibration.cache"}
    source = (kit / "builder.cpp").read_text()
    assert 'static const char kPrecision[] = "fp16";' in source
    assert "setFp16Mode(true)" in source
    # the frames are the camera's bytes (CHW); the labels ONNX Runtime's of the FP16 artefact
    images = _frames(manifest, tiny_data)
    for frame, image in zip(manifest["frames"], images, strict=True):
        pixels = np.fromfile(kit / frame["input"], dtype=np.uint8)
        assert np.array_equal(pixels, image.transpose(2, 0, 1).ravel())
    assert np.array_equal(_expected(kit, manifest), _ort_labels(folder / "model.fp16.onnx", images))
    script, readme = (kit / "run.sh").read_text(), (kit / "README.md").read_text()
    assert "make" in script and "./cmsnet_builder --weights network.weights" in script
    assert "--onnx=" not in script and "--fp16" not in script  # no trtexec command
    assert "Precision fp16." in readme and "generated builder" in readme


def test_igpu_fp16_kit_through_trtexec(
    runs: dict[str, Path], tiny_data: Path, tmp_path: Path
) -> None:
    """Through trtexec the board builds the FP32 graph with --fp16 (TensorRT lowers it itself);
    TensorRT 5.1's trtexec (the fake refuses any flag it does not parse) takes the flags."""
    folder, kit = runs["igpu"], tmp_path / "kit"
    report = _report(folder)
    manifest = make_kit(folder, kit, frames=2, iterations=5, via="trtexec")
    _check_files(kit, manifest, folder)
    assert manifest["builder"] is False and manifest["precision"] == "fp16"
    assert manifest["flags"] == ["--fp16"] and manifest["deployed"]["cache_header"] is None
    assert manifest["deployed"]["file"] == "model.onnx"
    assert manifest["deployed"]["sha256"] == _sha256(folder / "model.onnx")
    assert manifest["deployed"]["sha256"] == report["files"]["model.onnx"]["sha256"]
    assert manifest["tensorrt"]["generation"] == "5" and manifest["tensorrt"]["match"] == (
        "major.minor"
    )
    images = _frames(manifest, tiny_data)
    assert np.array_equal(_expected(kit, manifest), _ort_labels(folder / "model.fp16.onnx", images))
    assert np.array_equal(
        _expected(kit, manifest, "expected_fp32"), _ort_labels(folder / "model.onnx", images)
    )
    script, readme = (kit / "run.sh").read_text(), (kit / "README.md").read_text()
    assert "--onnx=model.onnx" in script and "--fp16" in script
    assert "--int8" not in script and "--calib=" not in script
    assert "trtexec flags: `--fp16`" in readme and "model.fp16.onnx" in readme
    result = run_kit_sh(kit, "5.1.5", "5")
    assert result.returncode == 0, result.stderr
    command = (kit / "results" / "command.txt").read_text()
    assert "--onnx=model.onnx" in command and "--fp16" in command and "--int8" not in command
    record, _ = ingest(kit, report=folder)
    assert record["artifact_description"] == {"target": "drive-px2-igpu", "precision": "fp16"}
    assert record["iterations"] == 5 and record["labels"] is None  # no bindings: timings only


# --- the PX2's discrete GPU: implicit INT8 needs its cache -------------------------------------


def test_implicit_int8_without_its_cache_is_refused(runs: dict[str, Path], tmp_path: Path) -> None:
    """A dGPU folder without calibration.cache, through trtexec: one line naming what is missing,
    nothing written. Whether the report lists the cache (the file lost since) or not (the run
    wrote none)."""
    source = runs["dgpu"]
    assert (source / "calibration.cache").is_file()
    lost = Path(shutil.copytree(source, tmp_path / "lost"))
    (lost / "calibration.cache").unlink()
    never = Path(shutil.copytree(lost, tmp_path / "never"))
    report = _report(never)
    del report["files"]["calibration.cache"]
    (never / "report.json").write_text(json.dumps(report))
    for folder, words in (
        (lost, "calibration.cache is missing"),
        (never, "implicit INT8 needs calibration.cache, which the folder lacks"),
    ):
        out = tmp_path / f"kit-{folder.name}"
        with pytest.raises(CmsnetError, match=re.escape(words)) as exc:
            make_kit(folder, out, frames=1, iterations=3, via="trtexec")
        assert "\n" not in str(exc.value) and str(folder) in str(exc.value)
        assert not out.exists() and not list(tmp_path.glob(f".{out.name}*"))
    # with the cache, the same folder makes its kit (the refusal is the cache's)
    kit = tmp_path / "kit"
    manifest = make_kit(source, kit, frames=1, iterations=3, via="trtexec")
    assert manifest["flags"] == ["--int8"] and manifest["deployed"]["file"] == "model.onnx"
    assert manifest["files"]["calibration.cache"] == _sha256(kit / "calibration.cache")
    assert "--calib=calibration.cache" in (kit / "run.sh").read_text()


# --- latency: exactly the figure latency_kind names -------------------------------------------

#: per-inference figures with h2d + compute + d2h = latency, each field distinct from the others
H2D = [0.41, 0.39, 0.45, 0.40, 0.52, 0.38]
COMPUTE = [7.9, 8.3, 8.1, 9.6, 8.0, 8.2]
D2H = [0.21, 0.20, 0.26, 0.22, 0.19, 0.24]
HOST = [9.1, 9.4, 9.0, 11.2, 9.3, 9.5]  # trtexec 5's "host walltime", not the GPU figure


def _stats(times: list[float]) -> dict[str, Any]:
    """The bench JSON's statistics, computed here."""
    t = np.asarray(times, dtype=np.float64)
    mean = float(t.mean())
    return {
        "iterations": len(t),
        "mean_ms": mean,
        "std_ms": float(t.std(ddof=1)),
        "min_ms": float(t.min()),
        "p50_ms": float(np.median(t)),
        "p90_ms": float(np.quantile(t, 0.9)),
        "max_ms": float(t.max()),
        "fps": 1000.0 / mean,
        "samples_ms": [round(x, 3) for x in times],
    }


def _assert_stats(got: dict[str, Any], times: list[float]) -> None:
    for key, value in _stats(times).items():
        assert got[key] == pytest.approx(value, rel=1e-9), key


def _results(kit: Path, board: dict[str, str]) -> Path:
    results = kit / "results"
    shutil.rmtree(results, ignore_errors=True)
    results.mkdir()
    (results / "board.txt").write_text("".join(f"{k}: {v}\n" for k, v in board.items()))
    return results


def _trtexec_results(kit: Path, manifest: dict[str, Any], version: str) -> list[float]:
    """results/ as run.sh leaves it on a TensorRT 8.6/10 board: --exportTimes records
    (sampleReporting.cpp's fields) and one --exportOutput per frame (the expected labels)."""
    results = _results(
        kit,
        {
            "tensorrt": version,
            "model_sha256": manifest["deployed"]["sha256"],
            "trtexec_status": "0",
        },
    )
    records, start = [], 100.0
    for h2d, compute, d2h in zip(H2D, COMPUTE, D2H, strict=True):
        records.append(
            {
                "startEnqMs": start,
                "endEnqMs": start + 0.05,
                "startH2dMs": start,
                "endH2dMs": start + h2d,
                "startComputeMs": start + h2d,
                "endComputeMs": start + h2d + compute,
                "startD2hMs": start + h2d + compute,
                "endD2hMs": start + h2d + compute + d2h,
                "h2dMs": h2d,
                "computeMs": compute,
                "d2hMs": d2h,
                "latencyMs": h2d + compute + d2h,
            }
        )
        start += 20.0
    (results / "times.json").write_text(json.dumps(records))
    for frame in manifest["frames"]:
        labels = np.fromfile(kit / frame["expected"], dtype=np.int32)
        (results / f"{frame['name']}.output.json").write_text(
            json.dumps(
                [
                    {
                        "name": manifest["output"]["name"],
                        "dimensions": "x".join(map(str, [1, *TINY_INPUT])),
                        "values": labels.tolist(),
                    }
                ]
            )
        )
    return [r["latencyMs"] for r in records]


def test_trtexec_latency_is_h2d_plus_compute_plus_d2h(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    """TensorRT 8.6/10: the latency is each record's latencyMs (H2D + compute + D2H, as
    latency_kind says), the compute figure its computeMs; swapped, every statistic differs."""
    kit = tmp_path / "kit"
    manifest = make_kit(runs["trt10"], kit, frames=1, iterations=len(COMPUTE))
    latency = _trtexec_results(kit, manifest, "10.3.0")
    record, path = ingest(kit)
    assert json.loads(path.read_text()) == record
    assert record["latency_kind"].startswith("trtexec latencyMs: host-to-device copy + compute")
    assert record["iterations"] == len(latency)
    _assert_stats(record["latency"]["1"], latency)
    assert latency == pytest.approx([h + c + d for h, c, d in zip(H2D, COMPUTE, D2H, strict=True)])
    _assert_stats(record["compute"], COMPUTE)
    assert record["latency"]["1"]["mean_ms"] > record["compute"]["mean_ms"] + 0.5
    assert record["labels"]["agreement"] == 1.0


def test_trtexec5_latency_is_the_gpu_time_not_the_host_walltime(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    """TensorRT 5: each "Average over 1 runs is X ms (host walltime is Y ms, …)" line gives X,
    the GPU time of the enqueue, as latency_kind says; not the host walltime Y."""
    kit = tmp_path / "kit"
    manifest = make_kit(runs["igpu"], kit, frames=1, iterations=len(COMPUTE), via="trtexec")
    results = _results(
        kit,
        {
            "tensorrt": "5.1.5",
            "model_sha256": manifest["deployed"]["sha256"],
            "trtexec_status": "0",
        },
    )
    (results / "trtexec.log").write_text(
        "[I] Building engine\n"
        + "".join(
            f"[I] Average over 1 runs is {gpu} ms (host walltime is {host} ms, 99% percentile "
            f"time is {gpu}).\n"
            for gpu, host in zip(COMPUTE, HOST, strict=True)
        )
    )
    record, _ = ingest(kit)
    assert record["latency_kind"].startswith("GPU time of the enqueue (TensorRT 5 trtexec")
    _assert_stats(record["latency"]["1"], COMPUTE)
    _assert_stats(record["compute"], COMPUTE)


def test_builder_latency_is_the_timed_copy_execute_copy(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    """The generated builder times host → device copy, enqueue and device → host copy between
    two CUDA events (read in its source, in that order); ingest's latency is those per-run
    times (results/times_ms.txt), as latency_kind says."""
    kit = tmp_path / "kit"
    make_kit(runs["igpu"], kit, frames=1, iterations=len(COMPUTE), via="builder")
    source = (kit / "builder.cpp").read_text()
    body = source[source.index("    float run() {") :]
    body = body[: body.index("\n    }\n")]
    order = [
        "cudaEventRecord(start, stream)",
        "cudaMemcpyHostToDevice",
        "context->enqueue(",
        "cudaMemcpyDeviceToHost",
        "cudaEventRecord(stop, stream)",
        "cudaEventElapsedTime(&ms, start, stop)",
    ]
    positions = [body.index(text) for text in order]
    assert positions == sorted(positions), body
    latency = [h + c + d for h, c, d in zip(H2D, COMPUTE, D2H, strict=True)]
    write_builder_results(kit, latency, precision="fp16", int8_ranges="none")
    record, _ = ingest(kit)
    assert record["latency_kind"] == (
        "generated C++ builder: host-to-device copy + execute + device-to-host per run"
    )
    _assert_stats(record["latency"]["1"], latency)
    assert record["labels"]["agreement"] == 1.0
