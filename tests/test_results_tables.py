"""The results tables in the README and docs/results.md are the committed reports, regenerated.

``benchmarks/results.py --check`` is what keeps them honest in CI; the other tests show it notices
a changed report, rewrites the tables from it, and copies fresh reports from artifacts/ trimmed.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "benchmarks" / "results.py"
REPORTS = REPO / "docs" / "results"


def _results(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,  # imports the package (torch with it) and reads ten reports: seconds, more under load
    )


@pytest.fixture
def project(tmp_path: Path) -> Path:
    """What the script reads and writes, copied: the two documents, the reports, the recipes."""
    root = tmp_path / "project"
    (root / "docs").mkdir(parents=True)
    shutil.copy(REPO / "README.md", root / "README.md")
    shutil.copy(REPO / "docs" / "results.md", root / "docs" / "results.md")
    shutil.copytree(REPORTS, root / "docs" / "results")
    shutil.copytree(REPO / "recipes", root / "recipes")
    return root


def _row(text: str, name: str) -> str:
    rows = [line for line in text.splitlines() if line.startswith("|") and f"`{name}`" in line]
    assert len(rows) == 1, rows
    return rows[0]


def test_the_tables_in_the_tree_match_the_committed_reports() -> None:
    done = _results("--check")
    assert done.returncode == 0, done.stderr


def _expected_cells(report: dict[str, Any]) -> list[str]:
    """The drop, agreement and latency cells, written here from report.json's raw numbers rather
    than by the package's formatters (which make the tables): a signed drop with a real minus
    (U+2212), bounds low then high, and the artefact's batch-1 latency before PyTorch's."""
    acc = report["accuracy"]
    drop_low, drop_high = acc["intervals"]["miou_drop_pp"]
    drop = f"{acc['miou_drop_pp']:+.2f} pp [{drop_low:+.2f}, {drop_high:+.2f}]"
    agree_low, agree_high = acc["intervals"]["pixel_agreement"]
    agreement = (
        f"{100 * acc['pixel_agreement']:.2f} % [{100 * agree_low:.2f}, {100 * agree_high:.2f}]"
    )
    art, ref = (report["latency"][who]["1"] for who in ("artifact", "reference"))
    latency = (
        f"{art['mean_ms']:.1f} ± {art['std_pct']:.0f} % / "
        f"{ref['mean_ms']:.1f} ± {ref['std_pct']:.0f} %"
    )
    return [drop.replace("-", "\u2212"), agreement, latency]


def test_each_row_shows_its_reports_figures() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    full = (REPO / "docs" / "results.md").read_text(encoding="utf-8")
    paths = sorted(REPORTS.glob("*.report.json"))
    assert paths, "no committed report"
    for path in paths:
        report = json.loads(path.read_text(encoding="utf-8"))
        acc, env = report["accuracy"], report["environment"]
        for text in (readme, full):
            row = _row(text, report["name"])
            for cell in _expected_cells(report):
                assert cell in row, (cell, row)
            assert f"×{report['speedup']:.2f}" in row
            assert f"{env['cpu']} ({env['isa']['class']}, {env['threads']} threads)" in row
            assert f"{len(report['data']['eval_frames'])} {report['data']['eval_split']}" in row
            assert env["date"][:10] in row
        # the committed copies are trimmed
        assert "bootstrap" not in acc
        assert all(
            "samples_ms" not in s for who in report["latency"].values() for s in who.values()
        )


def test_a_changed_report_fails_the_check_until_the_tables_are_rewritten(project: Path) -> None:
    path = sorted((project / "docs" / "results").glob("*.report.json"))[0]
    report = json.loads(path.read_text(encoding="utf-8"))
    report["accuracy"]["pixel_agreement"] = 0.87654
    report["accuracy"].pop("intervals", None)
    path.write_text(json.dumps(report), encoding="utf-8")

    failed = _results("--check", "--root", project)
    assert failed.returncode == 1
    assert "README.md" in failed.stderr and "docs/results.md" in failed.stderr

    assert _results("--root", project).returncode == 0
    assert "87.65 %" in _row((project / "README.md").read_text(encoding="utf-8"), report["name"])
    assert _results("--check", "--root", project).returncode == 0


def test_update_copies_fresh_reports_trimmed_and_marks_an_old_recipe(project: Path) -> None:
    source = sorted((project / "docs" / "results").glob("*.report.json"))[0]
    report = json.loads(source.read_text(encoding="utf-8"))
    name = report["name"]
    report["accuracy"]["bootstrap"] = {"units": ["seq"] * 1000}
    report["latency"]["artifact"]["1"]["samples_ms"] = [1.0] * 500
    report["recipe_sha256"] = "0" * 64  # made from another version of the recipe file,
    report["recipe"]["report"]["latency"]["iterations"] += 1  # which timed one run more
    fresh = project / "artifacts" / name / "report.json"
    fresh.parent.mkdir(parents=True)
    fresh.write_text(json.dumps(report), encoding="utf-8")

    done = _results("--update", "--root", project)
    assert done.returncode == 0, done.stderr
    copied = json.loads(source.read_text(encoding="utf-8"))
    assert "bootstrap" not in copied["accuracy"]
    assert "samples_ms" not in copied["latency"]["artifact"]["1"]
    assert (
        copied["latency"]["artifact"]["1"]["mean_ms"]
        == report["latency"]["artifact"]["1"]["mean_ms"]
    )
    assert copied["recipe_sha256"] == "0" * 64
    readme = (project / "README.md").read_text(encoding="utf-8")
    assert f"`{name}` †" in _row(readme, name)
    assert "† made from other settings than its recipe file's" in readme
    assert f"{name} †: report.latency.iterations: " in done.stdout


MAIN = "cm3_int8"  # its recipe sets quantize options, calibration included


def _edit_recipe(project: Path, old: str, new: str, name: str = MAIN) -> None:
    path = project / "recipes" / f"{name}.yaml"
    text = path.read_text(encoding="utf-8")
    assert text.count(old) == 1, old
    path.write_text(text.replace(old, new), encoding="utf-8")


def _marked(project: Path, name: str = MAIN) -> tuple[bool, subprocess.CompletedProcess[str]]:
    """Whether ``name``'s row carries the † in both tables, after rewriting them."""
    done = _results("--root", project)
    assert done.returncode == 0, done.stderr
    rows = [
        _row((project / doc).read_text(encoding="utf-8"), name)
        for doc in ("README.md", "docs/results.md")
    ]
    marks = {f"`{name}` †" in row for row in rows}
    assert len(marks) == 1, rows
    return marks.pop(), done


def test_a_comment_only_change_to_a_recipe_leaves_its_report_current(project: Path) -> None:
    path = project / "recipes" / f"{MAIN}.yaml"
    report = json.loads((project / "docs" / "results" / f"{MAIN}.report.json").read_text())
    # the shipped recipe's comments were rewritten since its report was made: already a case
    marked, done = _marked(project)
    assert not marked, f"{MAIN}'s recipe differs from its report's in comments only: {done.stdout}"
    # comments, blank lines, another spelling of the same mapping and of the same numbers
    _edit_recipe(project, "  - fuse_bn: {}\n", "\n  # fused before export\n  - fuse_bn:\n")
    _edit_recipe(project, "frames: 16,", "frames: 16,   # a comment inside a flow mapping\n")
    _edit_recipe(project, "threads: 2}", "threads: 2.0}  # two")
    path.write_text("# a new first line\n" + path.read_text(encoding="utf-8") + "# the end\n")
    assert sha256_of(path) != report["recipe_sha256"]
    marked, done = _marked(project)
    assert not marked, done.stdout
    assert f"{MAIN} †" not in done.stdout


@pytest.mark.parametrize(
    ("old", "new", "why"),
    [
        (  # a quantize option added (its default is false: the report has it, unset)
            "      per_channel: true\n",
            "      per_channel: true\n      equalize: true\n",
            "steps.3.quantize.equalize: true in the recipe, false in the report",
        ),
        (  # a calibration frame count changed
            "calibration: {frames: 16,",
            "calibration: {frames: 32,",
            "steps.3.quantize.calibration.frames: 32 in the recipe, 16 in the report",
        ),
        (  # a step added
            "  - fuse_bn: {}\n",
            "  - fuse_bn: {}\n  - prune: {ratio: 0.2}\n",
            "steps: 5 items in the recipe, 4 in the report",
        ),
        (  # other weights
            "checkpoints/cm3.safetensors",
            "checkpoints/cm0.safetensors",
            "model.checkpoint: ../artifacts/checkpoints/cm0.safetensors in the recipe",
        ),
    ],
)
def test_a_changed_setting_marks_the_report(project: Path, old: str, new: str, why: str) -> None:
    assert not _marked(project)[0]
    _edit_recipe(project, old, new)
    marked, done = _marked(project)
    assert marked
    assert f"{MAIN} †: {why}" in done.stdout
    readme = (project / "README.md").read_text(encoding="utf-8")
    assert "† made from other settings than its recipe file's" in readme
    assert _results("--check", "--root", project).returncode == 0


def test_the_weights_are_compared_by_sha256_when_they_are_here(project: Path) -> None:
    weights = project / "artifacts" / "checkpoints" / "cm3.safetensors"
    weights.parent.mkdir(parents=True)
    shutil.copy(REPO / "artifacts" / "checkpoints" / "cm3.safetensors", weights)
    assert not _marked(project)[0]  # the same bytes, in another checkout's folder
    weights.write_bytes(b"retrained")
    marked, done = _marked(project)
    assert marked
    assert "model.checkpoint: ../artifacts/checkpoints/cm3.safetensors is not the weights" in (
        done.stdout
    )


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_document_without_its_markers_is_one_clear_error(project: Path) -> None:
    readme = project / "README.md"
    readme.write_text(readme.read_text(encoding="utf-8").replace("<!-- results:end -->", ""))
    done = _results("--check", "--root", project)
    assert done.returncode == 2
    assert done.stderr.startswith("error: ") and "README.md" in done.stderr
    assert "Traceback" not in done.stderr
