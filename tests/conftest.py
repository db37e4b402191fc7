"""Shared fixtures. The real Kamino frames live outside the repository and are never copied in."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

#: Test modules that start Ray clusters: one worker runs them one after the other, as two Ray
#: heads on one machine may find each other's address file.
RAY_MODULES = {"test_cluster", "test_sweep"}


#: What CI provides (``.ci/run`` installs it, ``../shared`` is beside the clone): a test skipped
#: for the lack of one of these there would hide a broken install, so under ``CI`` it fails.
CI_PROVIDES = (
    "real Kamino frames",
    "corrupt Kamino sample",
    "chromium is not installed",
    "openvino is not installed",
    "no shipped checkpoint",
    *(f"could not import {name!r}" for name in ("ray", "tensorflow", "tf_keras", "openvino")),
)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # type: ignore[no-untyped-def]
    """Under ``CI``, a skip whose reason names something CI provides is a failure."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("CI") and not hasattr(report, "wasxfail"):
        reason = str(report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr)
        if any(word in reason for word in CI_PROVIDES):
            report.outcome = "failed"
            report.longrepr = f"skipped in CI, which provides what it lacks: {reason}"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """One xdist group per test module (``--dist loadgroup``): a module's module-scoped fixtures
    (quantized CM3s, trained checkpoints) are built once, by the worker that runs the module."""
    for item in items:
        module = item.module.__name__ if item.module else item.nodeid
        group = "ray" if module in RAY_MODULES else module
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session")
def kamino_root() -> Path:
    """The handful of real Kamino frames (``$KAMINO_ROOT`` or ``<repo>/../shared/kamino``)."""
    root = Path(os.environ.get("KAMINO_ROOT", REPO.parent / "shared" / "kamino"))
    if not root.is_dir():
        pytest.skip(f"real Kamino frames not available at {root}")
    return root


@pytest.fixture
def kamino_corrupt_root(kamino_root: Path) -> Path:
    """A real Kamino file cut short, beside ``kamino_root`` (``kamino-corrupt``)."""
    root = kamino_root.parent / "kamino-corrupt"
    if not root.is_dir():
        pytest.skip(f"corrupt Kamino sample not available at {root}")
    return root


TINY_INPUT = (65, 97)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small generated Kamino-format tree (16 frames at 120×192)."""
    from cmsnet_export.data.synth import generate

    root = tmp_path_factory.mktemp("kamino") / "tiny"
    generate(root, frames=16, seed=3, size=(120, 192), progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CM3 at 65×97 trained for a few steps on ``tiny_data``, its BatchNorm statistics then
    measured on those frames, so that it labels road and background as the frames have them.

    Nine steps (3 epochs) left BN's running statistics far from the batches' (momentum 0.1), and in
    eval mode the network called every pixel background: any two files agreed on every
    pixel, so no test on this fixture could tell a changed network from the one it came from.
    """
    import torch

    from cmsnet_export.checkpoint import load_checkpoint, save_checkpoint
    from cmsnet_export.data import load_frames, normalise_batch, scan_kamino
    from cmsnet_export.train import AugmentConfig, DataConfig, TrainConfig, train

    out = tmp_path_factory.mktemp("ckpt") / "cm3.safetensors"
    config = TrainConfig(
        arrangement="CM3",
        input_size=TINY_INPUT,
        data=DataConfig(root=tiny_data),
        augment=AugmentConfig(crop=None),
        output=out,
        epochs=10,
        batch_size=4,
        lr=0.02,
        val_every=10,
    )
    assert train(config, log=lambda _: None)["finished"]
    trained = load_checkpoint(out)
    _, images, _ = load_frames(scan_kamino(tiny_data).split("train"), TINY_INPUT)
    model = trained.model
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.reset_running_stats()
            m.momentum = None  # the plain average over the one batch below
    model.train()
    with torch.no_grad():
        model(torch.from_numpy(normalise_batch(images)))
    model.eval()
    return save_checkpoint(model, out, trained.class_names)


def sensitive_cm3(size: tuple[int, int] = TINY_INPUT):
    """A CM3 with random weights whose BatchNorm statistics were measured on random inputs and
    whose logits are centred per class: its labels vary over a frame and int8 rounding flips
    some of them, which a briefly trained network (near-constant labels) never shows."""
    import torch

    from cmsnet_export.models import build

    torch.manual_seed(0)
    model = build("CM3", input_size=size)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # running stats = plain average of the batches below
            with torch.no_grad():
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    model.train()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for _ in range(2):
            model(torch.rand(2, 3, *size, generator=g) * 2 - 1)
        model.eval()
        model.classifier.bias -= model.logits(torch.rand(2, 3, *size, generator=g) * 2 - 1).mean(
            dim=(0, 2, 3)
        )
    return model


def shipped_cm3_at(size: tuple[int, int], folder: Path) -> Path:
    """The shipped, trained CM3 as a checkpoint at ``size`` (it is fully convolutional, so its
    weights run unchanged at any input size): claims about a trained network, at test speed."""
    from cmsnet_export.checkpoint import load_checkpoint, save_checkpoint
    from cmsnet_export.models import build

    shipped = load_checkpoint(REPO / "artifacts" / "checkpoints" / "cm3.safetensors")
    model = build("CM3", input_size=size)
    model.load_state_dict(shipped.model.state_dict())
    return save_checkpoint(model, folder / "cm3.safetensors", shipped.class_names)


def confusion(truth: np.ndarray, predicted: np.ndarray, k: int) -> np.ndarray:
    """The k×k confusion matrix (rows: truth), pixels whose truth is no class (255) left out:
    computed here, not by the package, for tests that check its figures."""
    kept = truth < k
    codes = truth[kept].astype(np.int64) * k + predicted[kept].astype(np.int64)
    return np.bincount(codes, minlength=k * k).reshape(k, k)


def mean_iou(matrix: np.ndarray) -> float:
    """mIoU over the classes present in the ground truth (rows), as docs/metrics define it."""
    truth, diagonal = matrix.sum(axis=1), np.diag(matrix)
    union = truth + matrix.sum(axis=0) - diagonal
    return float(np.mean([diagonal[i] / union[i] for i in np.flatnonzero(truth)]))


def all_zeros_copy(source: Path, target: Path) -> Path:
    """``source``'s graph with class 0's classifier bias raised by 1e4, so it labels every pixel
    0: a deliberately lossy artefact whose scores against a reference are known in advance."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(source))
    classifier = [n for n in graph.graph.node if n.op_type == "Conv"][-1]
    bias = next(i for i in graph.graph.initializer if i.name == classifier.input[2])
    values = numpy_helper.to_array(bias).copy()
    values[0] += 1e4
    bias.CopyFrom(numpy_helper.from_array(values, bias.name))
    target.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(graph, str(target))
    return target


class _Tables(HTMLParser):
    """Every <table>'s rows as lists of cell texts (th and td alike), entities decoded."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.tables: list[list[list[str]]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "table":
            self.tables.append([])
        elif tag == "tr" and self.tables:
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None:
            self.tables[-1][-1].append("".join(self._cell))
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def html_table(page: str, header: list[str]) -> list[list[str]]:
    """The body rows of the page's one table whose header row is ``header``, parsed here with
    the standard library, so a test reads the cells a browser shows and not the writer's lists."""
    parser = _Tables()
    parser.feed(page)
    (rows,) = [t[1:] for t in parser.tables if t and t[0] == header]
    return rows


def write_recipe(path: Path, checkpoint: Path, data: Path, steps: str, extra: str = "") -> Path:
    """A recipe YAML with tiny latency settings, for tests."""
    path.write_text(
        f"""name: {path.stem}
model: {{checkpoint: {checkpoint}}}
data: {{root: {data}, eval_split: test}}
steps:
{steps}
report:
  latency: {{iterations: 3, warmup: 1, batches: [1], threads: 1}}
  examples: 2
{extra}"""
    )
    return path


class FakeClock:
    """A perf_counter that only moves when a fake runtime runs, and logs who ran: the timing
    loop's tests are exact and cost no real timing, whatever the machine's load."""

    def __init__(self) -> None:
        self.now = 0.0
        self.log: list[str] = []

    def __call__(self) -> float:
        return self.now

    def runtime(
        self, ms: float, spread: float, seed: int, *, drift: float = 0.0, name: str = ""
    ) -> Callable[[], None]:
        """A runtime taking ``ms`` × lognormal(0, spread) ms, slowing by ``drift`` per call
        (a machine getting busier slows everything on it alike)."""
        rng = np.random.default_rng(seed)
        calls = [0]

        def run() -> None:
            calls[0] += 1
            self.log.append(name)
            self.now += ms * (1 + drift * calls[0]) * rng.lognormal(0.0, spread) / 1000

        return run


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    from cmsnet_export import bench

    c = FakeClock()
    monkeypatch.setattr(bench.time, "perf_counter", c)
    return c


def write_builder_results(
    kit: Path, times: list[float], *, tensorrt: str = "5.1.5", **facts: str
) -> Path:
    """``kit``'s results/ as the generated builder brings them back from a board: board.txt,
    builder.txt (``facts`` over a 5.1.5 INT8 build's), times_ms.txt, and labels/ equal to the
    kit's expected labels."""
    manifest = json.loads((kit / "kit.json").read_text())
    major, minor, patch = (int(n) for n in tensorrt.split(".")[:3])
    results = kit / "results"
    shutil.rmtree(results, ignore_errors=True)
    (results / "labels").mkdir(parents=True)
    board = {"target": manifest["target"], "tensorrt": tensorrt,
             "model_sha256": manifest["deployed"]["sha256"], "builder_status": "0"}  # fmt: skip
    values = {
        "compiled_against": tensorrt,
        "library": str(1000 * major + 100 * minor + patch),  # NV_TENSORRT_VERSION
        "precision": "int8",
        "int8_ranges": "dynamic_range",
        "calibration_frames": "0",
        "runs": str(len(times)),
        "mean_ms": f"{np.mean(times):.6f}",
        "std_ms": f"{np.std(times, ddof=1):.6f}",
        **facts,
    }
    for name, lines in (("board.txt", board), ("builder.txt", values)):
        (results / name).write_text("".join(f"{k}: {v}\n" for k, v in lines.items()))
    (results / "times_ms.txt").write_text("".join(f"{t}\n" for t in times))
    for frame in manifest["frames"]:
        shutil.copy(
            kit / frame["expected"], results / "labels" / f"{frame['name']}.labels.int32.raw"
        )
    return results


FAKE_TRTEXEC = Path(__file__).with_name("fake_trtexec.py")


def run_kit_sh(
    kit: Path, version: str | None = "5.1.5", generation: str = "5", **env: str
) -> subprocess.CompletedProcess[str]:
    """A kit's run.sh under bash against the fake trtexec of ``generation`` (``version``: the
    TRT_VERSION the board states, None: unset), with none of this shell's TensorRT settings."""
    environ = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("FAKE_TRTEXEC", "TRT_VERSION", "TENSORRT_ROOT"))
    }
    environ.update(
        TRTEXEC=str(FAKE_TRTEXEC),
        FAKE_TRTEXEC_GENERATION=generation,
        PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}",
    )
    if version is not None:
        environ["TRT_VERSION"] = version
        environ.setdefault("FAKE_TRTEXEC_VERSION", version)
    environ.update(env)
    return subprocess.run(
        ["bash", str(kit / "run.sh")],
        env=environ, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
