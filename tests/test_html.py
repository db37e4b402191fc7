"""report.html: written by a real (tiny) recipe run, self-contained, and rendered by Chromium.

The browser half needs Debian's ``chromium`` (``apt-get install -y chromium``); without it those
tests are skipped with that reason, and the structural checks still run.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import html_table, write_recipe

from cmsnet_export.cli import main
from cmsnet_export.report import plots
from cmsnet_export.report.html import render_html

#: the low-res output is lossy (labels move at class boundaries), so the artefact's columns
#: differ from the reference's and a table reading the wrong one shows
STEPS = (
    "  - remove: {softmax: argmax, dropout: true, final_upsample: low_res}\n"
    "  - fuse_bn: {}\n  - export: {opset: 17}\n"
)
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# no network: keep Chromium from trying to reach anything (updates, sync, QUIC probes)
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture(scope="module")
def folder(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    tmp = tmp_path_factory.mktemp("html")
    main(
        [str(write_recipe(tmp / "page.yaml", tiny_checkpoint, tiny_data, STEPS)), "--out", str(tmp)]
    )
    return tmp / "page"


def chromium(args: list[str], tmp: Path) -> subprocess.CompletedProcess[str]:
    assert CHROMIUM is not None
    return subprocess.run(
        [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={tmp / 'profile'}", *args],
        capture_output=True,
        text=True,
        timeout=90,  # headless Chromium starts and renders one page: seconds, more under load
    )


def test_report_html_is_self_contained(folder: Path) -> None:
    html = (folder / "report.html").read_text()
    report = json.loads((folder / "report.json").read_text())
    assert html.startswith("<!DOCTYPE html>")
    assert "mIoU drop" in html and "speedup ×" in html and report["artifact_sha256"] in html
    assert html.count("<svg") >= 3  # latency box plot, conditions, layer MACs
    sources = re.findall(r'\bsrc="([^"]*)"', html)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)  # examples
    # nothing fetched from outside: no remote href/src, CSS url() only to in-page ids
    assert not re.search(r'(href|src)="(https?:)?//|url\((?!#)|@import', html)
    assert "Examples" in html and "disagreement" in html


def _pct(x: float | None) -> str:
    """A 0–1 fraction as the page writes it (two decimals, no sign), "–" when absent."""
    return "–" if x is None else f"{100 * x:.2f}"


def _pp(x: float, bounds: list[float] | None) -> str:
    """A drop in pp with its sign (a real minus) and its interval, as the page writes it."""

    def signed(v: float) -> str:
        return f"{v:+.2f}".replace("-", "−")

    return f"{signed(x)} pp" + (
        "" if bounds is None else f" [{signed(bounds[0])}, {signed(bounds[1])}]"
    )


def test_report_html_tables_hold_the_report_json_numbers(folder: Path) -> None:
    """Every cell of the per-class and per-condition tables, parsed from the page, is the raw
    number in report.json formatted here: a column reading the wrong field shows."""
    page = (folder / "report.html").read_text()
    acc = json.loads((folder / "report.json").read_text())["accuracy"]
    ref, art = acc["reference"], acc["artifact"]
    classes = html_table(
        page, ["class", "reference IoU", "artefact IoU", "reference acc", "pixels"]
    )
    assert classes == [
        [name, _pct(r["iou"]), _pct(art["per_class"][name]["iou"]), _pct(r["acc"]),
         f"{r['pixels']:,}"]
        for name, r in ref["per_class"].items()
    ]  # fmt: skip
    assert any(row[1] != row[2] for row in classes)  # else a column swap would not show
    intervals = acc["intervals"]
    header = ["condition", "frames", "sequences", "reference", "artifact", "drop",
              "pixel agreement %", "classes counted"]  # fmt: skip
    conditions = html_table(page, header)
    assert conditions == [
        [tag, str(r["frames"]), str(intervals["units_per_condition"][tag]), _pct(r["miou"]),
         _pct(art["per_condition"][tag]["miou"]),
         _pp(acc["per_condition_drop_pp"][tag], intervals["per_condition_drop_pp"].get(tag)),
         _pct(acc["per_condition_agreement"][tag]), ", ".join(r["classes_counted"])]
        for tag, r in ref["per_condition"].items()
    ]  # fmt: skip
    assert len(classes) == 10 and any(row[3] != row[4] for row in conditions)


def test_report_html_renders_in_chromium(folder: Path, tmp_path: Path) -> None:
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install -y chromium)")
    shot = tmp_path / "shot.png"
    url = (folder / "report.html").resolve().as_uri()
    done = chromium(
        [
            "--enable-logging=stderr",
            "--v=0",
            f"--screenshot={shot}",
            "--window-size=1200,2000",
            url,
        ],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    console = [ln for ln in done.stderr.splitlines() if ":CONSOLE" in ln or "Uncaught" in ln]
    assert not console, console  # the page has no script: any console message is a fault
    from matplotlib.image import imread

    pixels = imread(str(shot))[..., :3]
    assert pixels.shape[:2] == (2000, 1200)
    colours = np.unique((pixels.reshape(-1, 3) * 255).astype(np.uint8), axis=0)
    assert len(colours) > 50, "screenshot is (nearly) a single colour"
    dom = chromium(["--dump-dom", url], tmp_path)
    assert dom.returncode == 0
    assert "mIoU drop" in dom.stdout and dom.stdout.count("<svg") >= 3
    assert "<h2>Latency</h2>" in dom.stdout


def test_example_strip_colours_and_disagreement() -> None:
    images = np.zeros((2, 6, 8, 3), dtype=np.uint8)
    labels = np.zeros((2, 6, 8), dtype=np.uint8)
    labels[:, 3:] = 1
    ref = [lb.copy() for lb in labels]
    art = [lb.copy() for lb in labels]
    art[0][0, 0] = 3
    assert np.array_equal(plots.colourise(labels[0])[4, 0], plots.PALETTE[1])
    assert np.array_equal(plots.colourise(np.array([[255]]))[0, 0], [255, 255, 255])  # ignore
    mask = plots.disagreement(images[0], ref[0], art[0])
    assert np.array_equal(mask[0, 0], [255, 30, 30]) and mask[1:].max() == 0
    assert plots.example_strip(images, labels, ref, art) is not None
    assert plots.example_strip(images, labels, [], []) is None
    assert len(plots.PALETTE) == len(plots.CLASS_NAMES) == 10


def test_render_tolerates_a_report_without_batch_one(folder: Path) -> None:
    report = json.loads((folder / "report.json").read_text())
    report["latency"] = {"artifact": {}, "reference": {}}
    report["speedup"] = None
    html = render_html(report)
    assert "speedup ×–" in html and "<h2>Latency</h2>" in html
