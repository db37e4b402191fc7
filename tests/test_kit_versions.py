"""Version safety in every PX2 path (issue 32, item 4): a kit is made for one TensorRT version,
run.sh reads the board's before anything runs and refuses another, the calibration cache goes to
trtexec as it is (no header rewriting), an engine calibrated on trtexec's random data is refused
by run.sh and by ingest, and ingest refuses results of another version, of other files, or
incomplete — each with one line naming the file and both values. The C++ builder's results
folder (kit.json ``builder``) is read from hand-written files.

The board is tests/fake_trtexec.py (see its docstring for the behaviours it plays); the runs are
test_targets.py's module fixture, reused.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import test_targets
from conftest import run_kit_sh, write_builder_results
from test_end_to_end import _read_cache_independently

from cmsnet_export.deploy.ingest import (
    builder_results,
    ingest,
    read_manifest,
    trtexec5_times,
    trtexec_times,
)
from cmsnet_export.deploy.kit import make_kit
from cmsnet_export.errors import CmsnetError

#: test_targets.py's module fixture (the tiny CM3 built for the dGPU and for TensorRT 8.6), built
#: once for this module too
px2_runs = test_targets.px2_runs
TIMEOUT = 60
SYSTEM_TRT = [
    Path("/usr/include/NvInfer.h"),
    Path("/usr/include/aarch64-linux-gnu/NvInfer.h"),
    Path("/usr/include/x86_64-linux-gnu/NvInfer.h"),
    Path("/usr/include/x86_64-linux-gnu/NvInferVersion.h"),
    Path("/usr/lib/x86_64-linux-gnu/libnvinfer.so"),
    Path("/usr/lib/aarch64-linux-gnu/libnvinfer.so"),
]


@pytest.fixture(scope="module")
def kits(px2_runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The dGPU INT8 kit through trtexec for TensorRT 5.1.5 and for 5.0.2 (the builder's kit:
    tests/test_layer_program.py), and the TensorRT 8.6 FP32 kit."""
    root = tmp_path_factory.mktemp("kits")
    out = {}
    for name, run, version in (("5.1.5", "dgpu", "5.1.5"), ("5.0.2", "dgpu", "5.0.2")):
        out[name] = root / name
        make_kit(
            px2_runs[run],
            out[name],
            tensorrt_version=version,
            frames=2,
            iterations=5,
            via="trtexec",
        )
    out["8.6"] = root / "8.6"
    make_kit(px2_runs["trt"], out["8.6"], frames=1, iterations=5)
    return out


def _copy(kit: Path, tmp_path: Path, name: str = "kit") -> Path:
    return Path(shutil.copytree(kit, tmp_path / name))


def _bin(tmp_path: Path, **scripts: str) -> Path:
    """A folder of stand-in commands for the PATH (dpkg-query, python3, ...)."""
    folder = tmp_path / "bin"
    folder.mkdir(parents=True, exist_ok=True)
    for name, body in scripts.items():
        path = folder / name
        path.write_text("#!/bin/sh\n" + body + "\n")
        path.chmod(0o755)
    return folder


def _board(kit: Path) -> str:
    return (kit / "results" / "board.txt").read_text()


def _edit_board(kit: Path, key: str, value: str | None) -> None:
    """Replace (or with None, drop) a ``key:`` line of results/board.txt."""
    path = kit / "results" / "board.txt"
    lines = [line for line in path.read_text().splitlines() if not line.startswith(f"{key}:")]
    if value is not None:
        lines.append(f"{key}: {value}")
    path.write_text("\n".join(lines) + "\n")


# --- the kit: one version, its cache written once under that version's header -----------------


def _assert_the_artefacts_table_under(cache: Path, artefact: Path, header: str) -> None:
    """``cache`` parsed here as TensorRT's format is documented (not by the kit's reader): the
    artefact folder's tensor→scale table, no line more, under ``header``."""
    got_header, got = _read_cache_independently(cache)
    _, want = _read_cache_independently(artefact / "calibration.cache")
    assert got_header == header
    assert got == want and len(cache.read_text().splitlines()) == len(got) + 1
    assert len(got) > 10 and all(0 < v < np.inf for v in got.values())


def test_kit_records_its_version_and_the_cache_header_of_that_version(
    kits: dict[str, Path], px2_runs: dict[str, Path], tmp_path: Path
) -> None:
    manifest = read_manifest(kits["5.1.5"])
    assert manifest["tensorrt"]["kit_version"] == "5.1.5"
    assert manifest["tensorrt"]["match"] == "major.minor.patch"
    assert manifest["tensorrt"]["calibrator"] == "EntropyCalibration2"
    assert manifest["deployed"]["cache_header"] == "TRT-5105-EntropyCalibration2"
    assert {"model.onnx", "calibration.cache"} <= set(manifest["files"])
    _assert_the_artefacts_table_under(
        kits["5.1.5"] / "calibration.cache", px2_runs["dgpu"], "TRT-5105-EntropyCalibration2"
    )
    # before 5.1 the calibrator is IInt8EntropyCalibrator's, and that trtexec has no --calibOut
    older = read_manifest(kits["5.0.2"])
    assert older["deployed"]["cache_header"] == "TRT-5002-EntropyCalibration"
    _assert_the_artefacts_table_under(
        kits["5.0.2"] / "calibration.cache", px2_runs["dgpu"], "TRT-5002-EntropyCalibration"
    )
    assert older["calibration"]["written_cache"] is None
    assert "--engine=results/model.engine" in (kits["5.0.2"] / "run.sh").read_text()
    # without a cache the board needs the same major.minor only
    assert read_manifest(kits["8.6"])["tensorrt"]["match"] == "major.minor"
    # refused, one line, nothing written: 4.x gets no cache; versions the target's run.sh is
    # not for; a version not given in full
    for version, words in (
        ("4.1.3", "no calibration cache for TensorRT 4.1.3: TensorRT 4.x's trtexec attaches no"),
        ("6.0.1", "uses the trtexec of TensorRT 4.x, 5.0.x, 5.1.x, not 6.0.1"),
        ("5.1", "give the board's version as X.Y.Z"),
    ):
        out = tmp_path / f"kit-{version}"
        with pytest.raises(CmsnetError, match=words) as exc:
            make_kit(px2_runs["dgpu"], out, tensorrt_version=version, frames=1, via="trtexec")
        assert "\n" not in str(exc.value)
        assert not out.exists() and not list(tmp_path.glob(f".kit-{version}*"))
    with pytest.raises(CmsnetError, match=re.escape("TensorRT 8.6.x, not 10.3.0")):
        make_kit(px2_runs["trt"], tmp_path / "trt10", tensorrt_version="10.3.0")


def test_every_generated_run_sh_passes_bash_n(kits: dict[str, Path]) -> None:
    for name, kit in kits.items():
        text = (kit / "run.sh").read_text()
        assert "@@" not in text, name
        result = subprocess.run(
            ["bash", "-n", str(kit / "run.sh")], capture_output=True, text=True, timeout=TIMEOUT
        )
        assert result.returncode == 0, (name, result.stderr)


# --- run.sh: the board's version first --------------------------------------------------------


def _board_tree(root: Path, header: str | None = None, libs: tuple[str, ...] = ()) -> Path:
    """A TensorRT install under ``root`` (TENSORRT_ROOT): include/NvInfer.h of ``header``
    (X.Y.Z), lib/libnvinfer.so.<each of libs>."""
    if header is not None:
        (root / "include").mkdir(parents=True)
        major, minor, patch = header.split(".")
        (root / "include" / "NvInfer.h").write_text(
            f"#define NV_TENSORRT_MAJOR {major} //!< TensorRT major version.\n"
            f"#define NV_TENSORRT_MINOR {minor} //!< TensorRT minor version.\n"
            f"#define NV_TENSORRT_PATCH {patch} //!< TensorRT patch version.\n"
            f"#define NV_TENSORRT_SONAME_MAJOR {major}\n"
        )
    for lib in libs:
        (root / "lib").mkdir(parents=True, exist_ok=True)
        (root / "lib" / f"libnvinfer.so.{lib}").write_text("")
    return root


def test_run_sh_refuses_another_version_naming_both_and_builds_nothing(
    kits: dict[str, Path], tmp_path: Path
) -> None:
    """The PX2's likeliest TensorRT (4.1.3: NvInfer.h and libnvinfer.so.4) against the 5.1.5
    kit: exit 3, one line with both versions, trtexec never started; ingest says the same."""
    if any(p.exists() for p in SYSTEM_TRT):
        pytest.skip("this machine has a TensorRT of its own: the board's cannot be stood in for")
    kit = _copy(kits["5.1.5"], tmp_path)
    tree = _board_tree(tmp_path / "trt4", "4.1.3", ("4", "4.1.3"))
    calls = tmp_path / "trtexec-called"
    stand_ins = _bin(tmp_path, python3="exit 1", **{"dpkg-query": "exit 1"})
    result = run_kit_sh(
        kit,
        None,
        TENSORRT_ROOT=str(tree),
        FAKE_TRTEXEC_RECORD_CALIB=str(calls),
        PATH=f"{stand_ins}:{os.environ['PATH']}",
    )
    assert result.returncode == 3, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert "TensorRT 4.1.3" in line and "TensorRT 5.1.5" in line and "nothing was built" in line
    assert not calls.exists() and not (kit / "results" / "model.engine").exists()
    assert not (kit / "results" / "trtexec.log").exists()
    assert "tensorrt: 4.1.3" in _board(kit) and "libnvinfer.so.4.1.3 says 4.1.3" in _board(kit)
    with pytest.raises(
        CmsnetError, match=re.escape("run.sh refused to build: the board has TensorRT 4.1.3")
    ):
        ingest(kit)
    # the version as each source gives it: TRT_VERSION with a patch of its own (the cache needs
    # it), a header and a library that disagree, nothing at all
    for env, words in (
        ({"TRT_VERSION": "5.1.3"}, "the board has TensorRT 5.1.3 (TRT_VERSION) but this kit is"),
        (
            {"TENSORRT_ROOT": str(_board_tree(tmp_path / "mixed", "5.1.5", ("4",)))},
            "sources disagree: " + str(tmp_path / "mixed/include/NvInfer.h") + " says 5.1.5",
        ),
        ({"TENSORRT_ROOT": str(tmp_path / "none")}, "cannot read the board's TensorRT version"),
        (
            {"TENSORRT_ROOT": str(_board_tree(tmp_path / "so", None, ("5",)))},
            "known only as 5 (" + str(tmp_path / "so/lib/libnvinfer.so.5") + ")",
        ),
    ):
        result = run_kit_sh(kit, None, PATH=f"{stand_ins}:{os.environ['PATH']}", **env)
        assert result.returncode == 3, (env, result.stderr)
        (line,) = result.stderr.strip().splitlines()
        assert words in line and "5.1.5" in line, line
        assert not (kit / "results" / "trtexec.log").exists()


def test_run_sh_reads_the_version_from_each_source(kits: dict[str, Path], tmp_path: Path) -> None:
    """NvInfer.h, the library's file name, the libnvinfer5 package: each gives 5.1.5, which
    passes the check (here trtexec is then missing: exit 2, after the version check)."""
    if any(p.exists() for p in SYSTEM_TRT):
        pytest.skip("this machine has a TensorRT of its own")
    kit = _copy(kits["5.1.5"], tmp_path)
    dpkg = "echo 'install ok installed libnvinfer5 5.1.5-1+cuda10.0'"
    for name, tree, dpkg_body, source in (
        ("header", _board_tree(tmp_path / "h", "5.1.5"), "exit 1", "h/include/NvInfer.h"),
        (
            "library",
            _board_tree(tmp_path / "l", None, ("5", "5.1.5")),
            "exit 1",
            "libnvinfer.so.5.1.5",
        ),
        ("package", tmp_path / "nothing", dpkg, "dpkg libnvinfer5"),
    ):
        stand_ins = _bin(tmp_path / name, python3="exit 1", **{"dpkg-query": dpkg_body})
        result = run_kit_sh(
            kit,
            None,
            TENSORRT_ROOT=str(tree),
            TRTEXEC=str(tmp_path / "no-trtexec"),
            PATH=f"{stand_ins}:{os.environ['PATH']}",
        )
        assert result.returncode == 2 and "trtexec not found" in result.stderr, result.stderr
        board = _board(kit).splitlines()
        assert "tensorrt: 5.1.5" in board, board
        (origin,) = [line for line in board if line.startswith("tensorrt_from:")]
        assert source in origin, board


# --- the cache as it is; calibration on random data refused ----------------------------------


def test_the_cache_trtexec_reads_is_the_kits_byte_for_byte(
    kits: dict[str, Path], px2_runs: dict[str, Path], tmp_path: Path
) -> None:
    kit = _copy(kits["5.1.5"], tmp_path)
    given = tmp_path / "given.cache"
    result = run_kit_sh(kit, FAKE_TRTEXEC_RECORD_CALIB=str(given))
    assert result.returncode == 0, result.stderr
    assert given.read_bytes() == (kit / "calibration.cache").read_bytes()
    _assert_the_artefacts_table_under(given, px2_runs["dgpu"], "TRT-5105-EntropyCalibration2")
    command = (kit / "results" / "command.txt").read_text()
    assert "--calib=calibration.cache" in command and "--calibOut=" in command
    assert not (kit / "results" / "calibration.cache").exists()
    script = (kit / "run.sh").read_text()
    assert 'sed "1s' not in script and "TRT-$number" not in script  # nothing rewrites a header
    assert "calibration: cache: no calibration ran" in _board(kit)
    record, _ = ingest(kit)
    assert record["calibration"]["evidence"] == "cache"
    assert record["kit"]["cache_header"] == "TRT-5105-EntropyCalibration2"


@pytest.mark.parametrize(
    ("env", "run_sh_words", "ingest_words"),
    [
        (  # TensorRT rejects the cache, logs its calibration run on trtexec's random batch
            {"FAKE_TRTEXEC_REJECT_CACHE": "1"},
            "TensorRT calibrated: [I] [TRT] Starting Calibration with batch size 1.",
            "TensorRT calibrated on trtexec's own \\(random\\) data",
        ),
        (  # ... silently: the table it hands back through --calibOut has other scales
            {"FAKE_TRTEXEC_REJECT_CACHE": "1", "FAKE_TRTEXEC_QUIET_CALIBRATION": "1"},
            "calibration.written.cache holds other scales than calibration.cache",
            "scales of which .* are not calibration.cache's",
        ),
    ],
)
def test_an_engine_from_random_calibration_is_refused_by_run_sh_and_ingest(
    env: dict[str, str],
    run_sh_words: str,
    ingest_words: str,
    kits: dict[str, Path],
    tmp_path: Path,
) -> None:
    kit = _copy(kits["5.1.5"], tmp_path)
    result = run_kit_sh(kit, **env)
    assert result.returncode == 4, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert run_sh_words in line and "it is discarded" in line, line
    assert not (kit / "results" / "model.engine").exists()
    with pytest.raises(CmsnetError, match=re.escape("run.sh refused to build")):
        ingest(kit)
    _edit_board(kit, "refused", None)  # ingest reads the evidence itself, too
    with pytest.raises(CmsnetError, match=ingest_words):
        ingest(kit)


def test_before_5_1_the_log_must_show_the_cache_read(kits: dict[str, Path], tmp_path: Path) -> None:
    """trtexec 5.0 has no --calibOut: without TensorRT's "Reading Calibration Cache" line there
    is no evidence, and the engine is refused; with it, accepted."""
    kit = _copy(kits["5.0.2"], tmp_path)
    result = run_kit_sh(kit, "5.0.2")
    assert result.returncode == 4
    assert "no evidence that TensorRT 5.0.2 read calibration.cache" in result.stderr
    _edit_board(kit, "refused", None)
    with pytest.raises(CmsnetError, match=re.escape("no evidence that TensorRT 5.0.2 read")):
        ingest(kit)
    result = run_kit_sh(kit, "5.0.2", FAKE_TRTEXEC_LOG_CACHE_READ="1")
    assert result.returncode == 0, result.stderr
    record, _ = ingest(kit)
    assert "Reading Calibration Cache" in record["calibration"]["why"]
    assert record["device"]["tensorrt"] == "5.0.2"


def test_a_written_back_cache_with_the_kits_scales_is_evidence(
    kits: dict[str, Path], tmp_path: Path
) -> None:
    kit = _copy(kits["5.1.5"], tmp_path)
    result = run_kit_sh(kit, FAKE_TRTEXEC_WRITE_BACK="1")
    assert result.returncode == 0, result.stderr
    record, _ = ingest(kit)
    assert record["calibration"]["why"].startswith("TensorRT wrote back the kit's scales")


# --- ingest: the round trip and every way it is refused -----------------------------------------


@pytest.fixture(scope="module")
def finished(kits: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 5.1.5 kit after a good run.sh on the fake board."""
    kit = _copy(kits["5.1.5"], tmp_path_factory.mktemp("finished"))
    result = run_kit_sh(kit)
    assert result.returncode == 0, result.stderr
    return kit


def test_round_trip_and_each_way_ingest_refuses(
    finished: Path, px2_runs: dict[str, Path], tmp_path: Path
) -> None:
    record, _ = ingest(finished, tmp_path / "ok.json", report=px2_runs["dgpu"])
    assert record["iterations"] == 5 and record["device"]["tensorrt"] == "5.1.5"
    assert record["kit"]["tensorrt"] == "5.1.5" and record["labels"] is None

    def refused(mutate: Any, words: str) -> None:
        kit = _copy(finished, tmp_path, f"case{len(list(tmp_path.iterdir()))}")
        mutate(kit)
        with pytest.raises(CmsnetError, match=words) as exc:
            ingest(kit, tmp_path / "never.json")
        assert "\n" not in str(exc.value)
        assert not (tmp_path / "never.json").exists()

    refused(
        lambda k: _edit_board(k, "tensorrt", "5.1.3"),
        "results/board.txt: the board ran TensorRT 5.1.3 but the kit is for TensorRT 5.1.5",
    )
    refused(
        lambda k: (k / "model.onnx").write_bytes((k / "model.onnx").read_bytes() + b"\0"),
        r"model\.onnx: sha256 [0-9a-f]{64}, kit\.json records [0-9a-f]{64}",
    )
    refused(
        lambda k: _edit_board(k, "model_sha256", "0" * 64),
        r"board\.txt: the board built from a model\.onnx of sha256 0{64}, the kit's is [0-9a-f]{64}",
    )
    refused(
        lambda k: _edit_board(k, "cache_sha256", "0" * 64),
        r"board\.txt: the board built from a calibration\.cache of sha256 0{64}, the kit's is "
        r"[0-9a-f]{64}",
    )
    refused(lambda k: _edit_board(k, "trtexec_status", "1"), "trtexec_status 1, 0 expected")
    refused(lambda k: (k / "results" / "trtexec.log").unlink(), r"trtexec\.log is missing")
    refused(lambda k: (k / "results" / "board.txt").unlink(), r"board\.txt is missing")
    with pytest.raises(CmsnetError, match=r"artifact_sha256 [0-9a-f]{64}, the kit was made from"):
        ingest(finished, tmp_path / "x.json", report=px2_runs["trt"] / "report.json")

    # missing and wrong outputs of run_engine.py
    def outputs(kit: Path, size: int, write: bool = True) -> None:
        entries = []
        for frame in read_manifest(kit)["frames"]:
            path = kit / "results" / f"{frame['name']}.output.raw"
            if write:
                np.zeros(size, dtype=np.int32).tofile(path)
            entries.append(
                {
                    "frame": frame["name"],
                    "file": f"results/{path.name}",
                    "dtype": "int32",
                    "shape": [65, 97],
                }
            )
        (kit / "results" / "outputs.json").write_text(json.dumps(entries))

    refused(lambda k: outputs(k, 65 * 97, write=False), "the output of frame_000 is missing")
    refused(lambda k: outputs(k, 10), r"10 values, outputs\.json says shape \[65, 97\]")


@pytest.mark.parametrize(
    ("env", "code", "words"),
    [
        ({"FAKE_TRTEXEC_STATUS": "3"}, 1, "trtexec_status 3, 0 expected"),
        ({"FAKE_TRTEXEC_TIMES": "none"}, 0, "no 'Average over 1 runs is X ms' line"),
        ({"FAKE_TRTEXEC_TIMES": "malformed"}, 0, "line [0-9]+: 'nan' is not a time"),
    ],
)
def test_trtexec_failures_are_one_clear_error(
    env: dict[str, str], code: int, words: str, kits: dict[str, Path], tmp_path: Path
) -> None:
    kit = _copy(kits["5.1.5"], tmp_path)
    assert run_kit_sh(kit, **env).returncode == code
    with pytest.raises(CmsnetError, match=words):
        ingest(kit)


def test_timing_files_as_each_trtexec_writes_them(tmp_path: Path) -> None:
    """4.x's "Average" line has no host walltime; a line of another form is refused with its
    number; --exportTimes with a value that is not a time is refused."""
    log = tmp_path / "trtexec.log"
    log.write_text("Average over 1 runs is 8.5 ms (percentile time is 8.5).\n")
    assert trtexec5_times(log) == [8.5]
    log.write_text(
        "[I] Average over 1 runs is 8.5 ms (host walltime is 8.8 ms, 99% percentile time is 8.5).\n"
    )
    assert trtexec5_times(log) == [8.5]
    log.write_text("[I] Average over 1 runs is 8.5 ms\n")
    with pytest.raises(CmsnetError, match="line 1 is not trtexec's timing line"):
        trtexec5_times(log)
    times = tmp_path / "times.json"
    times.write_text(json.dumps([{"latencyMs": "n/a", "computeMs": 1.0}]))
    with pytest.raises(CmsnetError, match="record 0 latencyMs: 'n/a' is not a time"):
        trtexec_times(times)
    times.write_text(json.dumps([{"computeMs": 1.0}]))
    with pytest.raises(CmsnetError, match="record 0 lacks latencyMs"):
        trtexec_times(times)


# --- the C++ builder's results ---------------------------------------------------------------


def _builder_kit(kits: dict[str, Path], tmp_path: Path, **facts: str) -> Path:
    """The 5.1.5 kit as the builder path will bring it back: kit.json "builder": true, and
    results/ written as a board's builder writes them."""
    kit = _copy(kits["5.1.5"], tmp_path, f"builder{len(list(tmp_path.iterdir()))}")
    manifest = json.loads((kit / "kit.json").read_text())
    manifest["builder"] = True
    (kit / "kit.json").write_text(json.dumps(manifest))
    write_builder_results(kit, [8.0, 8.2, 8.4, 8.6], **facts)
    return kit


def test_builder_results_are_read_and_checked(kits: dict[str, Path], tmp_path: Path) -> None:
    kit = _builder_kit(kits, tmp_path)
    record, _ = ingest(kit)
    assert record["labels"]["agreement"] == 1.0 and record["iterations"] == 4
    assert record["runtime"] == "tensorrt 5.1.5 builder" and record["kit"]["builder"]
    assert record["latency"]["1"]["mean_ms"] == pytest.approx(8.3)
    facts, times, _ = builder_results(kit, read_manifest(kit))
    assert facts["int8_ranges"] == "dynamic_range" and len(times) == 4
    for facts_, words in (
        (
            {"compiled_against": "5.1.3"},
            "compiled against TensorRT 5.1.3, the kit is for TensorRT 5.1.5",
        ),
        (
            {"library": "4001"},
            r"libnvinfer 4001 \(getInferLibVersion\), the kit is for TensorRT 5.1.5 \(5105\)",
        ),
        ({"precision": "fp32"}, "the builder built fp32, the kit is int8"),
        ({"runs": "5"}, r"times_ms\.txt: 4 times, builder\.txt says runs: 5"),
        ({"mean_ms": "9.0"}, "the times average 8.3000 ms, builder.txt says mean_ms: 9.0"),
        ({"std_ms": ""}, "lacks std_ms"),
        ({"int8_ranges": "none"}, "int8_ranges: 'none' for an int8 kit"),
    ):
        with pytest.raises(CmsnetError, match=words):
            ingest(_builder_kit(kits, tmp_path, **facts_))
    broken = _builder_kit(kits, tmp_path)
    (broken / "results" / "labels" / "frame_001.labels.int32.raw").unlink()
    with pytest.raises(CmsnetError, match="the builder's labels of frame_001 are missing"):
        ingest(broken)
    short = _builder_kit(kits, tmp_path)
    (short / "results" / "labels" / "frame_000.labels.int32.raw").write_bytes(b"\0" * 12)
    with pytest.raises(CmsnetError, match=r"12 bytes, 65×97 int32 labels are 25220"):
        ingest(short)
    failed = _builder_kit(kits, tmp_path)
    _edit_board(failed, "builder_status", "134")
    with pytest.raises(CmsnetError, match="builder_status 134, 0 expected"):
        ingest(failed)
