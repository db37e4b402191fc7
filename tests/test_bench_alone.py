"""bench.py is copied alone to a board, so it must run where the package cannot be imported.

Nothing else would notice if it stopped: here the package is always importable, so an import of
``cmsnet_export`` in bench.py would pass every other test. The file is therefore copied into an
empty folder and run by a Python that cannot import the package, and its import statements are
read: none names the package, and the only relative one is the guarded import of the error type,
whose fallback defines that name in the file itself. What it writes alone is checked too: the
statistics of each batch, recomputed by the standard library from the runs it lists.
"""

from __future__ import annotations

import ast
import json
import shutil
import site
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from cmsnet_export.bench import stats

BENCH = Path(__file__).resolve().parents[1] / "cmsnet_export" / "bench.py"
#: bench.py's one relative import: the CLI's error type, which its ImportError fallback defines.
GUARDED = ("errors", "CmsnetError")


def _alone(folder: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """``python ARGS`` in ``folder``, by a Python that cannot import cmsnet_export.

    -I: no PYTHONPATH, no user site, not the cwd; -S: no site, so none of its .pth files, which
    is where the editable install of cmsnet_export lives; numpy and ONNX Runtime come from the
    site-packages folders themselves.
    """
    boot = (
        f"import sys, runpy; sys.path += {site.getsitepackages()!r}; "
        "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    return subprocess.run(
        [sys.executable, "-I", "-S", "-c", boot, *args],
        cwd=folder,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_bench_runs_copied_alone_where_the_package_cannot_be_imported(tmp_path: Path) -> None:
    shutil.copy(BENCH, tmp_path / "bench.py")
    (tmp_path / "probe.py").write_text("import cmsnet_export\n")
    probe = _alone(tmp_path, "probe.py")
    assert probe.returncode != 0 and "No module named 'cmsnet_export'" in probe.stderr

    helped = _alone(tmp_path, "bench.py", "--help")
    assert helped.returncode == 0, helped.stderr
    assert helped.stdout.startswith("usage: bench.py") and "--iterations" in helped.stdout

    # the error path uses the file's own error type: one line, no traceback, exit 2
    missing = _alone(tmp_path, "bench.py", "missing.onnx")
    assert missing.returncode == 2, missing.stderr
    assert missing.stderr == "error: missing.onnx: ONNX file not found\n"


def test_bench_imports_nothing_from_the_package() -> None:
    tree = ast.parse(BENCH.read_text(encoding="utf-8"))
    absolute: list[str] = []
    relative: list[ast.ImportFrom] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            absolute += [a.name for a in node.names if a.name.split(".")[0] == "cmsnet_export"]
        elif isinstance(node, ast.ImportFrom) and node.level:
            relative.append(node)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("cmsnet_export"):
            absolute.append(str(node.module))
    assert absolute == []
    assert [(n.module, [a.name for a in n.names]) for n in relative] == [(GUARDED[0], [GUARDED[1]])]

    # … and that import is guarded: alone, its ImportError handler defines the name instead
    (guard,) = [t for t in ast.walk(tree) if isinstance(t, ast.Try) and relative[0] in t.body]
    (handler,) = guard.handlers
    assert isinstance(handler.type, ast.Name) and handler.type.id == "ImportError"
    defined = {n.name for n in handler.body if isinstance(n, ast.ClassDef)}
    assert defined == {GUARDED[1]}


def _expected(samples: list[float], batch: int) -> dict[str, float]:
    """The thesis's statistics from the raw runs by the standard library, not NumPy as bench.py
    computes them: sample std (n − 1), percentiles interpolated linearly between order statistics."""
    mean, cuts = statistics.fmean(samples), statistics.quantiles(samples, n=100, method="inclusive")
    std = statistics.stdev(samples)
    return {
        "iterations": len(samples),
        "mean_ms": mean,
        "std_ms": std,
        "std_pct": 100 * std / mean,
        "min_ms": min(samples),
        "p50_ms": cuts[49],
        "p90_ms": cuts[89],
        "p99_ms": cuts[98],
        "max_ms": max(samples),
        "fps": 1000 * batch / mean,
    }


def test_the_statistics_are_those_of_the_runs() -> None:
    """Skewed runs, batch 4: the mean, the n − 1 std, each percentile and the FPS."""
    runs = [4.0, 1.0, 3.0, 2.0, 10.0, 2.5, 1.5]
    got = stats(runs, 4, "onnxruntime", 1)
    assert {k: got[k] for k in _expected(runs, 4)} == pytest.approx(_expected(runs, 4), rel=1e-12)
    assert got["samples_ms"] == runs


def test_the_bench_file_holds_the_statistics_of_its_own_runs(tmp_path: Path) -> None:
    """bench.py run alone on a MatMul writes, per batch, statistics that are those of the runs
    it lists (rounded to the µs, hence the tolerances), and as many runs as asked."""
    weight = numpy_helper.from_array(np.ones((256, 256), np.float32), "w")
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["y"])],
        "matmul",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 256, 256])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 256, 256])],
        [weight],
    )
    onnx.save(
        helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "m.onnx"
    )
    shutil.copy(BENCH, tmp_path / "bench.py")
    args = ("--iterations", "9", "--warmup", "1", "--no-stop", "--batches", "1", "--threads", "1")
    done = _alone(tmp_path, "bench.py", "m.onnx", *args, "--out", "r.json")
    assert done.returncode == 0, done.stderr
    got = json.loads((tmp_path / "r.json").read_text())["latency"]["1"]
    runs = got["samples_ms"]
    expected = _expected(runs, 1)
    assert len(runs) == 9 and got["timing"]["runs"] == 9
    # a run rounded by ≤ 0.5 µs moves every ms statistic by < 1 µs, so FPS by < 1 µs/mean and
    # std/mean by < 1 µs/mean · (1 + std/mean): however skewed the runs on a loaded machine
    share = 1e-3 / expected["mean_ms"]
    ratio = 1 + expected["std_ms"] / expected["mean_ms"]
    tolerance = dict.fromkeys(expected, 1e-3) | {
        "std_pct": 100 * share * ratio,
        "fps": share * got["fps"],
    }
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, abs=tolerance[key]), key
    assert got["timing"]["estimate"] == pytest.approx(statistics.median(runs), abs=1e-3)
