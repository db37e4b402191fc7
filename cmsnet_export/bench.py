"""Time an ONNX artefact on the machine it will run on, with nothing but numpy and a runtime.

The report's latency is measured on the build machine; what matters is the target (an ARM64
board in a vehicle). This module is the report's timing harness on its own, and it stays one
self-contained file because it is copied alone to the board (``python bench.py model.onnx``),
where the package is not installed: it imports only the standard library and numpy at import
time and the runtime (ONNX Runtime or OpenVINO) when it runs. The one name it takes from the
package, the error type the CLI prints as one line, is imported under a guard that defines it
here when the file runs alone. tests/test_bench_alone.py runs the copied file where
``cmsnet_export`` cannot be imported, and reads its imports; code this file needs from the
package moves into it (as :func:`stats`, :func:`cpu_name` and :func:`sha256` did), never the
other way. Because the package imports those measurement primitives from here, a number on the
target and in a report is computed by the same code. The JSON it writes carries the artefact's
sha256, so ``cmsnet-export compare`` can put the target's latency in place of the report's.
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

RUNTIMES = ("onnxruntime", "openvino")
#: OpenVINO's CPU plugin runs float ops in bf16 by default on CPUs with AMX/AVX-512 BF16 (as
#: this one); an artefact is timed and compared as written, in f32 for its float parts.
OPENVINO_PRECISION = "f32"
_ORT_DTYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(uint8)": np.uint8,
    "tensor(int8)": np.int8,
    "tensor(int32)": np.int32,
    "tensor(int64)": np.int64,
}

try:  # inside the package: the user-error type the CLI prints as one line
    from .errors import CmsnetError
except ImportError:  # copied alone to a target

    class CmsnetError(Exception):  # type: ignore[no-redef]
        def __init__(self, message: str, path: str | Path | None = None) -> None:
            super().__init__(f"{path}: {message}" if path else message)
            self.message, self.path = message, path


def stats(
    times_ms: Sequence[float] | np.ndarray, batch: int, runtime: str, threads: int
) -> dict[str, Any]:
    """The thesis's latency statistics (mean, std in % of the mean, percentiles, FPS)."""
    t = np.asarray(times_ms, dtype=np.float64)
    mean = float(t.mean())
    std = float(t.std(ddof=1)) if len(t) > 1 else 0.0
    return {
        "runtime": runtime,
        "threads": threads,
        "batch": batch,
        "iterations": len(t),
        "mean_ms": mean,
        "std_ms": std,
        "std_pct": 100 * std / mean if mean else 0.0,
        "min_ms": float(t.min()),
        "p50_ms": float(np.percentile(t, 50)),
        "p90_ms": float(np.percentile(t, 90)),
        "p99_ms": float(np.percentile(t, 99)),
        "max_ms": float(t.max()),
        "fps": 1000.0 * batch / mean if mean else 0.0,
        "samples_ms": [round(float(x), 3) for x in t],
    }


def cpu_name() -> str:
    """The CPU model (x86 ``model name``; on ARM the implementer/part or the board's model)."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
    except OSError:
        info = ""
    for line in info.splitlines():
        if line.startswith(("model name", "Model name")):
            return line.split(":", 1)[1].strip()
    fields = dict(
        (k.strip(), v.strip()) for k, _, v in (ln.partition(":") for ln in info.splitlines()) if v
    )
    if "CPU implementer" in fields:
        return f"ARM implementer {fields['CPU implementer']} part {fields.get('CPU part', '?')}"
    return platform.processor() or platform.machine()


#: CPU flags (``/proc/cpuinfo``) that change how int8 runs, most capable first: AMX tiles, a
#: VNNI dot product (``vpdpbusd``, 32-bit accumulation), AVX-512, AVX2 (``vpmaddubsw``: pairs
#: of u8×s8 products added in 16 bits, with saturation), and ARM's int8 dot product.
ISA_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni", "avx512f", "avx2", "asimddp", "i8mm")


def cpu_isa() -> dict[str, Any]:
    """The int8-relevant instruction sets of this CPU and their class.

    The class is what decides whether an int8 artefact computes the same numbers here as where
    it was built: ``amx`` and ``vnni`` accumulate u8×s8 products in 32 bits, ``avx512`` and
    ``avx2`` (no VNNI) add pairs of them in 16 bits and saturate on 8-bit weights.
    """
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
    except OSError:
        info = ""
    flags: set[str] = set()
    for line in info.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags.update(value.split())
    present = [f for f in ISA_FLAGS if f in flags]
    if "amx_int8" in flags:
        isa_class = "amx"
    elif {"avx512_vnni", "avx_vnni"} & flags:
        isa_class = "vnni"
    elif "avx512f" in flags:
        isa_class = "avx512"
    elif "avx2" in flags:
        isa_class = "avx2"
    elif "asimddp" in flags:
        isa_class = "arm-dotprod"
    else:
        isa_class = platform.machine() or "unknown"
    return {"class": isa_class, "flags": present}


def board_model() -> str | None:
    """The board name on device-tree systems (Jetson, Raspberry Pi), which says more than the CPU."""
    try:
        return Path("/proc/device-tree/model").read_text(errors="replace").strip("\x00\n ") or None
    except OSError:
        return None


def host_description() -> dict[str, Any]:
    """The machine a number was measured on, in the one vocabulary every JSON the package writes
    uses (a bench run's ``device``, a report's ``environment``), so compare reads one set of keys.
    """
    return {
        "cpu": cpu_name(),
        "isa": cpu_isa(),
        "board": board_model(),
        "machine": platform.machine(),
        "hostname": platform.node(),
        "system": f"{platform.system()} {platform.release()}",
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }


def rss_mb() -> float:
    """Current resident set size (Linux /proc), in MiB; 0 where /proc is missing."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return 0.0


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


#: ONNX Runtime's graph optimisation levels, by the names callers pass to :func:`ort_session`.
ORT_OPTIMIZATION = {"all": "ORT_ENABLE_ALL", "disabled": "ORT_DISABLE_ALL"}


def _onnxruntime() -> Any:
    try:
        import onnxruntime as ort
    except ImportError:
        raise CmsnetError("onnxruntime is not installed (pip install onnxruntime)") from None
    return ort


def ort_providers(requested: Sequence[str] | None = None) -> list[str]:
    """Execution providers to use: the requested ones that are present, CPU last as fallback."""
    available = _onnxruntime().get_available_providers()
    wanted = list(requested or ["CPUExecutionProvider"])
    missing = [p for p in wanted if p not in available]
    if missing:
        raise CmsnetError(
            f"execution providers {missing} are not available here (available: {available})"
        )
    return wanted if "CPUExecutionProvider" in wanted else [*wanted, "CPUExecutionProvider"]


def ort_session(
    model: str | Path | bytes,
    threads: int,
    providers: Sequence[str] | None = None,
    optimization: Literal["all", "disabled"] = "all",
    profile_prefix: str | None = None,
) -> Any:
    """The one place an ONNX Runtime session is set up (bench and every predictor).

    It lives in this file because bench.py must run alone on a target; ``runtimes`` builds its
    predictors on it. ``threads`` intra-op threads and one inter-op thread: the graphs run one
    node at a time, and a second pool would only compete for the same cores. ``model`` is a file
    or a serialised graph, and ``optimization="disabled"`` serves a caller that reads
    intermediate tensors, which fusion would remove (bias correction's tapped graph). With a
    ``profile_prefix`` the session's profiler writes there (:func:`kernel_profiles`). Log
    severity is the process's (the CLI lowers it once), not a session's.
    """
    ort = _onnxruntime()
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = getattr(
        ort.GraphOptimizationLevel, ORT_OPTIMIZATION[optimization]
    )
    if profile_prefix is not None:
        options.enable_profiling = True
        options.profile_file_prefix = profile_prefix
    chosen = ort_providers(providers)
    source = model if isinstance(model, bytes) else str(model)
    try:
        return ort.InferenceSession(source, options, providers=chosen)
    except Exception as exc:  # onnxruntime raises its own untyped errors for bad graphs
        where = None if isinstance(model, bytes) else model
        raise CmsnetError(f"ONNX Runtime cannot load the model: {exc}", where) from None


def kernel_profiles(
    models: Mapping[str, tuple[str | Path | bytes, Mapping[str, Any]]],
    threads: int,
    runs: int,
    warmup_s: float = 0.0,
) -> dict[str, list[list[tuple[str, float]]]]:
    """Each model's ``runs`` runs (a model: the file or bytes and its feeds) as ONNX Runtime's
    profiler saw them: (op type, ms) of every kernel it ran, in its optimised graph (QLinearConv,
    ReorderOutput: what the CPU really ran, which the ONNX file does not name).

    The models run in turn in blocks of :data:`BLOCK` runs as :func:`time_blocks` times them
    (the order reversed every other block), so the machine's drift reaches each alike; all are
    warmed first for at least 3 runs each and ``warmup_s``
    seconds, as a kernel timed from an idle core runs up to twice as slow as after a few hundred
    ms of work (clocks, caches). Profiling slows every run a little: read shares and kernel
    times from it, wall time from :func:`time_runs`.
    """
    with tempfile.TemporaryDirectory(prefix="cmsnet-profile-") as tmp:
        sessions = {
            name: (
                ort_session(model, threads, profile_prefix=os.path.join(tmp, f"profile{i}")),
                feeds,
            )
            for i, (name, (model, feeds)) in enumerate(models.items())
        }
        timed: dict[str, list[bool]] = {name: [] for name in sessions}

        def run(name: str, counted: bool) -> None:
            session, feeds = sessions[name]
            session.run(None, feeds)
            timed[name].append(counted)

        warm, start = 0, time.perf_counter()
        while warm < 3 or time.perf_counter() - start < warmup_s:
            for name in sessions:
                run(name, False)
            warm += 1
        names, done = list(sessions), 0
        while done < runs:
            count = min(BLOCK, runs - done)
            for name in names if (done // BLOCK) % 2 == 0 else names[::-1]:
                if len(names) > 1:
                    run(name, False)  # untimed, as in time_blocks: the last one's threads go quiet
                for _ in range(count):
                    run(name, True)
            done += count
        out = {}
        for name, (session, _) in sessions.items():
            with open(session.end_profiling()) as f:
                out[name] = _runs_of(json.load(f), timed[name])
    return out


def _runs_of(events: list[dict[str, Any]], timed: list[bool]) -> list[list[tuple[str, float]]]:
    """The timed runs of one profile (``timed``: one flag per run, in order): each run's
    kernels (op type, ms), matched to their run by time stamp."""
    windows = sorted((e["ts"], e["ts"] + e["dur"]) for e in events if e.get("name") == "model_run")
    if len(windows) != len(timed):
        raise RuntimeError(f"the profile holds {len(windows)} runs, {len(timed)} were made")
    windows = [w for w, counted in zip(windows, timed, strict=True) if counted]
    per_run: list[list[tuple[str, float]]] = [[] for _ in windows]
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time"):
            continue
        for i, (begin, end) in enumerate(windows):
            if begin <= e["ts"] <= end:
                per_run[i].append((e["args"]["op_name"], e["dur"] / 1000))
                break
    return per_run


def ort_runtime(session: Any) -> str:
    """How reports name an ONNX Runtime session: its version and the providers it really uses."""
    return f"onnxruntime {_onnxruntime().__version__} " + ",".join(session.get_providers())


class LoadedModel:
    """One loaded model: its input description and a callable that runs a batch."""

    def __init__(
        self, path: Path, runtime: str, providers: Sequence[str] | None, threads: int
    ) -> None:
        self.providers: list[str] = []
        if runtime == "onnxruntime":
            self._load_ort(path, providers, threads)
        elif runtime == "openvino":
            self._load_openvino(path, providers, threads)
        else:
            raise CmsnetError(f"unknown runtime {runtime!r}; choose from {', '.join(RUNTIMES)}")

    def _load_ort(self, path: Path, providers: Sequence[str] | None, threads: int) -> None:
        _onnxruntime()
        self.rss_loaded_mb = rss_mb()  # the library itself is not the session's memory
        session = ort_session(path, threads, providers)
        inp = session.get_inputs()[0]
        self.input_name = inp.name
        self.shape: list[int | str | None] = list(inp.shape)
        if inp.type not in _ORT_DTYPES:
            raise CmsnetError(f"input {inp.name!r} has unsupported type {inp.type}", path)
        self.dtype = np.dtype(_ORT_DTYPES[inp.type])
        self.metadata = session.get_modelmeta().custom_metadata_map
        self.providers = session.get_providers()
        self.runtime = ort_runtime(session)
        name = self.input_name
        self.run: Callable[[np.ndarray], object] = lambda x: session.run(None, {name: x})

    def _load_openvino(self, path: Path, providers: Sequence[str] | None, threads: int) -> None:
        try:
            import openvino as ov
        except ImportError:
            raise CmsnetError(
                "OpenVINO is not installed (pip install openvino, or the package's "
                "[openvino] extra)"
            ) from None
        self.rss_loaded_mb = rss_mb()
        device = providers[0] if providers else "CPU"
        core = ov.Core()
        try:
            model = core.read_model(str(path))
            options: dict[str, Any] = {"INFERENCE_PRECISION_HINT": OPENVINO_PRECISION}
            if device == "CPU":
                options["INFERENCE_NUM_THREADS"] = threads
            compiled = core.compile_model(model, device, options)
        except Exception as exc:  # OpenVINO raises RuntimeError subclasses for bad graphs
            raise CmsnetError(f"OpenVINO cannot compile the model: {exc}", path) from None
        # OpenVINO's ONNX reader keeps metadata_props in the model's rt_info under "framework"
        framework = model.get_rt_info()["framework"] if model.has_rt_info("framework") else {}
        self.metadata = {k: v.astype(str) for k, v in framework.items()}
        port = compiled.inputs[0]
        pshape = port.get_partial_shape()
        self.input_name = port.get_any_name()
        self.shape = [d.get_length() if d.is_static else None for d in pshape]
        self.dtype = np.dtype(port.get_element_type().to_dtype())
        self.providers = [device]
        self.runtime = f"openvino {ov.get_version().split('-')[0]} {device} ({OPENVINO_PRECISION})"
        request = compiled.create_infer_request()
        self.run = lambda x: request.infer({0: x})

    def batch_is_static(self) -> bool:
        return isinstance(self.shape[0], int) and self.shape[0] > 0


#: The artefact metadata's entry prefix (cmsnet_export/artefact_metadata.py; repeated here so
#: this file runs alone on a target).
METADATA_PREFIX = "cmsnet."


def describe_input(runner: LoadedModel, path: Path) -> dict[str, Any] | None:
    """What the artefact's own metadata says it is, checked against the graph bench times.

    Timing feeds random data of the graph's input type, so preprocessing changes no number; but
    a graph whose input contradicts its metadata (say float32 where it claims uint8 NHWC) is not
    the artefact the report describes, and timing it would measure the wrong thing.
    """
    fields = {
        k[len(METADATA_PREFIX) :]: json.loads(v)
        for k, v in runner.metadata.items()
        if k.startswith(METADATA_PREFIX)
    }
    if "input" not in fields:
        return None
    spec = fields["input"]
    channels = runner.shape[3] if spec.get("layout") == "NHWC" else runner.shape[1]
    if spec.get("dtype") != str(runner.dtype) or channels not in (3, None):
        raise CmsnetError(
            f"its metadata says the input is {spec.get('dtype')} {spec.get('layout')}, but the "
            f"graph takes {runner.dtype} {runner.shape}",
            path,
        )
    keys = ("arrangement", "precision", "target", "input", "output", "calibration")
    return {k: fields.get(k) for k in keys}


def random_input(
    shape: Sequence[int | str | None], dtype: np.dtype, batch: int, seed: int = 0
) -> np.ndarray:
    """Random data of the graph's input type: camera-like bytes for uint8, [-1, 1] for floats."""
    dims = list(shape)
    if any(not isinstance(d, int) or d <= 0 for d in dims[1:]):
        raise CmsnetError(
            f"the input shape {dims} has symbolic dimensions besides the batch; "
            "export with a static input size to benchmark it"
        )
    full = (batch, *(int(d) for d in dims[1:]))  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return rng.integers(max(info.min, 0), min(info.max, 255) + 1, full, dtype=dtype)
    return rng.uniform(-1.0, 1.0, full).astype(dtype)


def time_runs(run: Callable[[Any], object], x: Any, iterations: int, warmup: int) -> list[float]:
    """Milliseconds of ``iterations`` calls of ``run(x)``, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        run(x)
    samples = []
    for _ in range(iterations):
        start = time.perf_counter()
        run(x)
        samples.append((time.perf_counter() - start) * 1000)
    return samples


@dataclass(frozen=True)
class StopRule:
    """Stop timing once the estimate's ``ci`` interval lies within ±``rel_halfwidth`` of it.

    Runs are timed in blocks (:data:`BLOCK` runs of each runtime, alternating which goes first).
    The estimate is the median time of a lone runtime, or, timing a reference and an artefact
    together, the ratio of their medians (the speedup): medians, because latencies are skewed
    and this machine stalls single runs, which a mean would carry. Its interval is a percentile
    bootstrap over blocks (:func:`block_bootstrap`): whole blocks are resampled, each with both
    runtimes' runs, so the interval reflects the drift the two share within a block (interleaving
    keeps that drift out of the ratio itself: both runtimes see the same mixture of loads), and
    the block, not the run, is the independent unit. It is the more efficient of the two sound
    choices: simulated (5 % noise per run, ±3 %), the distribution-free interval for the median
    of the per-block ratios (exact coverage, no resampling) needed 80 runs of each in the median
    to stop, this one 35 (50 once held to :data:`MIN_BLOCKS`).
    The rule is checked after every block from ``min_runs`` runs of each on (raised to
    :data:`MIN_BLOCKS` blocks): stopping when an interval is narrow enough is a fixed-width
    sequential interval (Chow and Robbins, 1965), whose coverage tends to the nominal one as the
    width shrinks; the width depends on the spread, not on where the estimate lies, so stopping
    does not pick a lucky value. At the default rule the interval it stopped at held the true
    ratio in 92 % of simulated runs, for a nominal 95 % (:data:`MIN_BLOCKS`).
    """

    #: the recipe schema (pydantic) validates this dataclass as it is, unknown keys refused
    __pydantic_config__: ClassVar[dict[str, str]] = {"extra": "forbid"}

    ci: float = 0.95
    rel_halfwidth: float = 0.03
    min_runs: int = 50

    def __post_init__(self) -> None:
        if not 0.5 < self.ci < 1:
            raise ValueError(f"ci must lie strictly between 0.5 and 1, got {self.ci}")
        if not 0 < self.rel_halfwidth < 1:
            raise ValueError(
                f"rel_halfwidth must lie strictly between 0 and 1, got {self.rel_halfwidth}"
            )
        if self.min_runs < 1:
            raise ValueError(f"min_runs must be at least 1, got {self.min_runs}")


#: Timed runs of each runtime per block: the unit the bootstrap resamples. Short, so that both
#: runtimes of a block see about the same machine; long enough that one lead run per block (see
#: :func:`time_blocks`) costs little.
BLOCK = 5
#: Fewer blocks give no interval, and the rule waits for this many: over few blocks a bootstrap
#: interval is too narrow (simulated at the default rule, 5 % noise per run, the interval it
#: stopped at held the true ratio in 89.7 % of 300 runs from 6 blocks on, 91.3 % from 8, 92.3 %
#: from 10, for a nominal 95 %).
MIN_BLOCKS = 10
#: Bootstrap resamples per interval (a few to a hundred milliseconds here, once per block).
RESAMPLES = 1000
#: The confidence of the interval reported when no stop rule is used (a fixed count).
REPORTED_CI = 0.95


def block_bootstrap(
    blocks: Sequence[np.ndarray], ci: float, resamples: int = RESAMPLES, seed: int = 0
) -> list[tuple[float, float]] | None:
    """Percentile intervals of the median (one runtime) or of the first runtime's median over
    each other's (several), resampling whole blocks: ``blocks[i]`` is runtime i's blocks × runs
    array (a short last block padded with NaN). None with fewer than :data:`MIN_BLOCKS` blocks.
    Seeded: the same runs give the same interval."""
    n = len(blocks[0])
    if n < MIN_BLOCKS:
        return None
    pick = np.random.default_rng(seed).integers(0, n, (resamples, n))
    median = np.nanmedian if any(np.isnan(b).any() for b in blocks) else np.median
    medians = [median(b[pick].reshape(resamples, -1), axis=1) for b in blocks]
    alpha = 100 * (1 - ci) / 2
    return [
        (float(np.percentile(q, alpha)), float(np.percentile(q, 100 - alpha)))
        for q in _quantities(medians)
    ]


def _quantities(medians: Sequence[Any]) -> list[Any]:
    """What is estimated from the runtimes' medians: the lone one, or the first over each other."""
    return [medians[0]] if len(medians) == 1 else [medians[0] / m for m in medians[1:]]


def time_blocks(
    runs: Sequence[Callable[[], object]],
    iterations: int,
    warmup: int,
    stop: StopRule | None,
    on_block: Callable[[int], None] | None = None,
) -> tuple[list[list[float]], list[dict[str, Any]]]:
    """Time each of ``runs`` in alternating blocks until ``stop`` holds or ``iterations`` runs.

    Returns the milliseconds of each run of each, and one record per estimate: the median time
    of a lone runtime, else the first runtime's median over each other's (its speedup), with its
    interval, the rule and the runs it took (:class:`StopRule` says why these statistics). With
    several runtimes each block is led by one untimed run: alternating run by run would let one
    runtime's thread pool, still spinning after its last call, steal cores from the other (seen
    here: ONNX Runtime 45 → 58 ms right after a PyTorch call). ``on_block(runs)`` is called after
    every block (progress bars).
    """
    for _ in range(warmup):
        for run in runs:
            run()
    samples: list[list[float]] = [[] for _ in runs]
    least = max(stop.min_runs, BLOCK * MIN_BLOCKS) if stop else iterations
    ci = stop.ci if stop else REPORTED_CI
    stopped = False
    while len(samples[0]) < iterations and not stopped:
        count = min(BLOCK, iterations - len(samples[0]))
        order = list(range(len(runs)))
        for i in order if (len(samples[0]) // BLOCK) % 2 == 0 else order[::-1]:
            if len(runs) > 1:
                runs[i]()  # untimed: lets the other runtime's threads go quiet
            for _ in range(count):
                start = time.perf_counter()
                runs[i]()
                samples[i].append((time.perf_counter() - start) * 1000)
        if on_block is not None:
            on_block(count)
        if stop is not None and len(samples[0]) >= least:
            stopped = all(
                interval is not None
                and max(x - interval[0], interval[1] - x) <= stop.rel_halfwidth * x
                for x, interval in _estimates(samples, ci)
            )
    record = {
        "rule": asdict(stop) if stop else None,
        "block": BLOCK,
        "blocks": -(-len(samples[0]) // BLOCK),
        "runs": len(samples[0]),
        "max_runs": iterations,
        "stopped_by": "interval" if stopped else "count",
        "confidence": ci,
        "resamples": RESAMPLES,
    }
    statistic = "ratio of medians" if len(runs) > 1 else "median (ms)"
    return samples, [
        {"statistic": statistic, "estimate": x, "interval": list(interval) if interval else None}
        | record
        for x, interval in _estimates(samples, ci)
    ]


def _estimates(
    samples: Sequence[Sequence[float]], ci: float
) -> list[tuple[float, tuple[float, float] | None]]:
    """Each estimate and its interval (None: too few blocks) from the runs so far."""
    intervals = block_bootstrap([_as_blocks(s) for s in samples], ci)
    points = _quantities([float(np.median(s)) for s in samples])
    return [(x, intervals[i] if intervals else None) for i, x in enumerate(points)]


def _as_blocks(runs: Sequence[float]) -> np.ndarray:
    """Runs as a blocks × :data:`BLOCK` array, a short last block padded with NaN."""
    padded = np.full(-(-len(runs) // BLOCK) * BLOCK, np.nan)
    padded[: len(runs)] = runs
    return padded.reshape(-1, BLOCK)


def bench(
    onnx_path: str | Path,
    runtime: str = "onnxruntime",
    providers: Sequence[str] | None = None,
    iterations: int = 500,
    warmup: int = 20,
    batches: Sequence[int] = (1, 4),
    threads: int = 2,
    seed: int = 0,
    stop: StopRule | None = StopRule(),
) -> dict[str, Any]:
    """Time ``onnx_path`` at each batch size on random inputs; returns the bench record.

    ``iterations`` runs per batch size at most, fewer once ``stop`` holds for the median
    latency (None: exactly ``iterations``). A graph with a static batch of 1 is timed at batch
    1 only; the other batch sizes are listed under ``skipped`` with the reason, not treated as
    an error (it is how TensorRT-bound artefacts are exported).
    """
    path = Path(onnx_path)
    _check_arguments(path, iterations, warmup, batches)
    runner = LoadedModel(path, runtime, providers, threads)
    description = describe_input(runner, path)
    if description is None:
        print(
            f"bench: {path}: no cmsnet-export metadata; timing the graph's own input type "
            f"({runner.dtype} {runner.shape})",
            file=sys.stderr,
        )
    first = runner.shape[0] if isinstance(runner.shape[0], int) and runner.batch_is_static() else 1
    runner.run(random_input(runner.shape, runner.dtype, first, seed))
    # what the session holds once loaded and warmed on one frame: weights, arena, kernels
    runtime_mb = round(rss_mb() - runner.rss_loaded_mb, 1)
    latency, skipped = _time_batches(runner, batches, iterations, warmup, threads, seed, stop)
    return {
        "kind": "cmsnet-bench",
        "version": 1,
        "artifact": str(path),
        "artifact_sha256": sha256(path),
        "artifact_bytes": path.stat().st_size,
        "artifact_description": description,
        "runtime": runner.runtime,
        "threads": threads,
        "iterations": iterations,
        "stop": asdict(stop) if stop else None,
        "warmup": warmup,
        "input": {
            "name": runner.input_name,
            "dtype": str(runner.dtype),
            "shape": [d if isinstance(d, int) else "batch" for d in runner.shape],
        },
        "device": {**host_description(), "providers": runner.providers, "numpy": np.__version__},
        "latency": latency,
        "skipped": skipped,
        "memory": {"runtime_mb": runtime_mb},
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _check_arguments(path: Path, iterations: int, warmup: int, batches: Sequence[int]) -> None:
    if not path.is_file():
        raise CmsnetError("ONNX file not found", path)
    if iterations < 1 or warmup < 0:
        raise CmsnetError("iterations must be ≥ 1 and warmup ≥ 0")
    if not batches or any(b < 1 for b in batches):
        raise CmsnetError(f"batch sizes must be ≥ 1, got {list(batches)}")


def _time_batches(
    runner: LoadedModel,
    batches: Sequence[int],
    iterations: int,
    warmup: int,
    threads: int,
    seed: int,
    stop: StopRule | None,
) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Statistics per batch size, and the batch sizes a static-batch graph cannot take."""
    latency: dict[str, dict[str, Any]] = {}
    skipped: dict[str, str] = {}
    for batch in sorted(set(batches)):
        if runner.batch_is_static() and runner.shape[0] != batch:
            skipped[str(batch)] = (
                f"not timed: the graph has a static batch of {runner.shape[0]} "
                "(export with dynamic_batch: true to time other batch sizes)"
            )
            continue
        x = random_input(runner.shape, runner.dtype, batch, seed)
        (samples,), (timing,) = time_blocks(
            [functools.partial(runner.run, x)], iterations, warmup, stop
        )
        latency[str(batch)] = {**stats(samples, batch, runner.runtime, threads), "timing": timing}
    return latency, skipped


def fresh_process_memory_mb(
    path: str | Path,
    providers: Sequence[str] | None = None,
    threads: int = 2,
    runtime: str = "onnxruntime",
) -> float | None:
    """``bench``'s ``runtime_mb`` for ``path``, measured in a new process (None if that fails).

    In a long-lived process a new session reuses memory that earlier work freed, so its RSS
    delta says little (a recipe run read 0.0 MB for CM3 INT8 that way).
    """
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        command = [sys.executable, str(Path(__file__).resolve()), str(path), "--runtime", runtime]
        command += ["--iterations", "1", "--warmup", "0", "--batches", "1", "--no-stop"]
        command += ["--threads", str(threads), "--out", str(out)]
        if providers:
            command += ["--providers", ",".join(providers)]
        if subprocess.run(command, capture_output=True, text=True).returncode or not out.exists():
            return None
        return float(json.loads(out.read_text())["memory"]["runtime_mb"])


def default_output(result: dict[str, Any]) -> Path:
    """``<artefact stem>.bench-<host>.json`` in the current folder (one file per device)."""
    host = "".join(c if c.isalnum() or c in "-_" else "_" for c in result["device"]["hostname"])
    return Path(f"{Path(result['artifact']).stem}.bench-{host or 'unknown'}.json")


def write_bench(result: dict[str, Any], out: str | Path | None = None) -> Path:
    path = Path(out) if out is not None else default_output(result)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2), encoding="utf-8")
    return path


def summary_lines(result: dict[str, Any]) -> list[str]:
    """One line per batch size (and per skipped one), for terminals."""
    lines = [
        f"{result['artifact']} on {result['device']['cpu']} — {result['runtime']}, {result['threads']} threads"
    ]
    for batch, s in result["latency"].items():
        lines.append(
            f"batch {batch}: {s['mean_ms']:.2f} ms ± {s['std_pct']:.1f} % "
            f"(p50 {s['p50_ms']:.2f}, p99 {s['p99_ms']:.2f}), {s['fps']:.1f} FPS, {s['iterations']} runs"
            + _stop_text(s.get("timing"))
        )
    for batch, why in result["skipped"].items():
        lines.append(f"batch {batch}: {why}")
    return lines


def _stop_text(timing: dict[str, Any] | None) -> str:
    """How a batch's timing ended, for the summary line ("" for records from before the rule)."""
    if not timing:
        return ""
    interval = timing["interval"]
    spread = f" [{interval[0]:.2f}, {interval[1]:.2f}]" if interval else ""
    why = {"interval": "stopped: interval within the rule", "count": "the full count"}
    return f"; median {timing['estimate']:.2f} ms{spread}, {why[timing['stopped_by']]}"


def stop_rule(ci: float, rel_halfwidth: float, min_runs: int, enabled: bool) -> StopRule | None:
    """The rule from command-line options (both CLIs), with the option names in the error."""
    if not enabled:
        return None
    try:
        return StopRule(ci, rel_halfwidth, min_runs)
    except ValueError as exc:
        raise CmsnetError(f"stop rule: {exc} (--stop-ci, --stop-halfwidth, --min-runs)") from None


def parse_batches(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise CmsnetError(f"expected batch sizes such as 1,4, got {text!r}") from None
    if not values or any(v < 1 for v in values):
        raise CmsnetError(f"batch sizes must be ≥ 1, got {text!r}")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cmsnet_export.bench`` / ``python bench.py``: the CLI without typer or rich."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("artifact", type=Path)
    parser.add_argument("--runtime", choices=RUNTIMES, default="onnxruntime")
    parser.add_argument(
        "--providers", default="", help="comma-separated, e.g. CUDAExecutionProvider"
    )
    parser.add_argument("--iterations", type=int, default=500, help="runs per batch, at most")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--stop-ci", type=float, default=StopRule.ci)
    parser.add_argument("--stop-halfwidth", type=float, default=StopRule.rel_halfwidth)
    parser.add_argument("--min-runs", type=int, default=StopRule.min_runs)
    parser.add_argument(
        "--no-stop", action="store_true", help="time exactly --iterations runs (no stop rule)"
    )
    parser.add_argument("--batches", default="1,4")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    try:
        result = bench(
            args.artifact,
            args.runtime,
            [p for p in args.providers.split(",") if p] or None,
            args.iterations,
            args.warmup,
            parse_batches(args.batches),
            args.threads,
            stop=stop_rule(args.stop_ci, args.stop_halfwidth, args.min_runs, not args.no_stop),
        )
        out = write_bench(result, args.out)
    except CmsnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(summary_lines(result)))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
