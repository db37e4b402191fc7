"""compare: ranking under constraints, reasons for losing, ties, refusals, bench replacement.

Reports are synthetic dicts written as JSON (only the fields compare reads), so every case is
exact and the file runs in a second.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from conftest import html_table
from hypothesis import given
from hypothesis import strategies as st

from cmsnet_export.cli import main
from cmsnet_export.errors import CmsnetError
from cmsnet_export.latency import stats
from cmsnet_export.report.compare import Constraints, compare, mark_pareto
from cmsnet_export.report.format import COMPARE_HEADER

RUNTIME = "onnxruntime 1.32.0 CPUExecutionProvider"


def latency(fps: float, batch: int = 1, runtime: str = RUNTIME) -> dict[str, Any]:
    ms = 1000.0 * batch / fps
    return stats([ms * 0.99, ms, ms * 1.01], batch, runtime, 2)


def fake_report(
    name: str,
    fps: float,
    drop_pp: float,
    reference_miou: float = 0.60,
    cpu: str = "Xeon",
    isa: str = "vnni",
    threads: int = 2,
    runtime: str = RUNTIME,
    size: int = 8_000_000,
    conditions: dict[str, float] | None = None,
) -> dict[str, Any]:
    miou = reference_miou - drop_pp / 100
    return {
        "name": name,
        "artifact": "model.onnx",
        "artifact_sha256": f"sha-{name}",
        "artifact_bytes": size,
        "precision": "int8",
        "speedup": fps / 10,
        "model": {
            "arrangement": "CM3",
            "params_keras": 2_144_586,
            "macs_artifact_onnx": 188_122_560,
        },
        "steps": [{"name": "fuse_bn"}, {"name": "export"}, {"name": "quantize"}],
        "accuracy": {
            "reference": {"miou": reference_miou},
            "artifact": {"miou": miou},
            "miou_drop_pp": drop_pp,
            "per_condition_drop_pp": conditions or {"day": drop_pp, "night": drop_pp * 2},
        },
        "latency": {
            "artifact": {"1": latency(fps, 1, runtime), "4": latency(fps * 1.5, 4, runtime)},
            "reference": {"1": latency(10.0, 1, "pytorch")},
        },
        "environment": {"cpu": cpu, "isa": {"class": isa}, "threads": threads},
    }


def write(tmp: Path, *reports: dict[str, Any]) -> list[str]:
    paths = []
    for r in reports:
        folder = tmp / r["name"]
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "report.json").write_text(json.dumps(r))
        paths.append(str(folder / "report.json"))
    return paths


def fake_bench(tmp: Path, name: str, sha: str, fps: float, device: str = "Cortex-A78AE") -> str:
    runtime = "onnxruntime 1.20.0 CPUExecutionProvider"
    path = tmp / f"{name}.bench.json"
    path.write_text(
        json.dumps(
            {
                "kind": "cmsnet-bench",
                "artifact": "model.onnx",
                "artifact_sha256": sha,
                "runtime": runtime,
                "threads": 4,
                "device": {"cpu": device, "machine": "aarch64", "hostname": "orin"},
                "latency": {"1": latency(fps, 1, runtime)},
                "skipped": {},
                "date": "2026-01-01T00:00:00+00:00",
            }
        )
    )
    return str(path)


def run_json(args: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    capsys.readouterr()
    main(["compare", *args, "--json"])
    return json.loads(capsys.readouterr().out)


def test_picks_best_under_constraints_and_says_why_others_lost(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = write(
        tmp_path,
        fake_report("fast_lossy", fps=100, drop_pp=2.0),
        fake_report("balanced", fps=80, drop_pp=0.5),
        fake_report("accurate", fps=50, drop_pp=0.3),
        fake_report("dominated", fps=60, drop_pp=0.8),
        fake_report("slow", fps=40, drop_pp=0.6),
    )
    result = run_json([*paths, "--min-fps", "45", "--max-miou-drop", "1.0"], capsys)
    decision = result["decision"]
    assert decision["best"] == "balanced"
    lost = decision["lost"]
    assert lost["fast_lossy"].startswith("fails --max-miou-drop 1: drops 2.00 pp (1.00 pp over)")
    assert lost["slow"].startswith("fails --min-fps 45: 40.0 FPS (5.0 FPS short)")
    assert lost["dominated"].startswith("dominated by balanced")
    assert "lower FPS at batch 1 than balanced (50.0 vs 80.0)" in lost["accurate"]
    rows = {r["name"]: r for r in result["rows"]}
    assert [r["name"] for r in result["rows"]][:2] == ["fast_lossy", "balanced"]  # ranked by fps
    assert {n for n, r in rows.items() if r["pareto"]} == {"fast_lossy", "balanced", "accurate"}
    assert rows["balanced"]["worst_condition"] == "night"
    assert rows["balanced"]["worst_drop_pp"] == pytest.approx(1.0)
    assert rows["balanced"]["fps_4"] == pytest.approx(120, rel=1e-3)
    assert rows["balanced"]["std_pct"] == pytest.approx(1.0, rel=1e-2)
    # the terminal output says the same
    main(["compare", *paths, "--min-fps", "45", "--max-miou-drop", "1.0"])
    err = capsys.readouterr().err
    assert "Best satisfying --min-fps 45 and --max-miou-drop 1 by FPS at batch 1: balanced" in err
    assert "dominated: dominated by balanced" in err


def test_worst_condition_bound_refuses_a_variant_the_mean_flatters(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # "pruned" is better than its reference on the mean (a negative drop, as a class the reference
    # predicted by mistake can make it) but lost the dusty frames; the mean bound alone takes it
    paths = write(
        tmp_path,
        fake_report("pruned", fps=40, drop_pp=-1.7, conditions={"day": -2.0, "dusty": 4.83}),
        fake_report("int8", fps=30, drop_pp=0.1, conditions={"day": 0.1, "dusty": 0.4}),
    )
    mean_only = run_json([*paths, "--max-miou-drop", "0.3"], capsys)
    assert mean_only["decision"]["best"] == "pruned"
    both = run_json([*paths, "--max-miou-drop", "0.3", "--max-condition-drop", "1.5"], capsys)
    decision = both["decision"]
    assert decision["best"] == "int8"
    assert decision["constraints"] == {
        "min_fps": None,
        "max_miou_drop": 0.3,
        "max_condition_drop": 1.5,
    }
    assert decision["lost"]["pruned"] == (
        "fails --max-condition-drop 1.5: drops 4.83 pp in dusty (3.33 pp over)"
    )
    nothing = compare(paths, Constraints(min_fps=35, max_condition_drop=1.5))["decision"]
    assert nothing["best"] is None
    assert nothing["closest"]["text"] == (
        "Closest to being met: --min-fps, by int8, which meets --max-condition-drop but reaches "
        "only 30.0 FPS (5.0 FPS short); relaxing --min-fps to 30 would admit it."
    )


def test_sort_key_changes_the_choice(tmp_path: Path) -> None:
    paths = write(
        tmp_path,
        fake_report("fast", fps=100, drop_pp=0.9),
        fake_report("accurate", fps=50, drop_pp=0.1),
    )
    assert (
        compare(paths, Constraints(max_miou_drop=1.0), sort="miou")["decision"]["best"]
        == "accurate"
    )
    assert (
        compare(paths, Constraints(max_miou_drop=1.0), sort="drop")["decision"]["best"]
        == "accurate"
    )
    assert compare(paths, Constraints(max_miou_drop=1.0))["decision"]["best"] == "fast"
    with pytest.raises(CmsnetError, match="unknown sort key 'speed'"):
        compare(paths, sort="speed")


def test_ties_are_broken_deterministically_and_said(tmp_path: Path) -> None:
    paths = write(
        tmp_path,
        fake_report("b_less_accurate", fps=80.04, drop_pp=0.9),
        fake_report("a_more_accurate", fps=80.01, drop_pp=0.4),
    )
    decision = compare(paths, Constraints(min_fps=50))["decision"]
    assert decision["best"] == "a_more_accurate"  # equal at the 0.1 FPS shown: mIoU decides
    assert decision["tie"] == (
        "a_more_accurate ties b_less_accurate on FPS at batch 1 (80.0); chosen by higher "
        "mIoU % (59.60 vs 59.10)."
    )
    assert "lost the tie-break" in decision["lost"]["b_less_accurate"]
    # identical in every key: the name decides, whatever order the files come in
    same = write(
        tmp_path / "same",
        fake_report("zeta", fps=80, drop_pp=0.5),
        fake_report("alpha", fps=80, drop_pp=0.5),
    )
    for order in (same, same[::-1]):
        d = compare(order)["decision"]
        assert d["best"] == "alpha"
        assert d["tie"].endswith("chosen by name (alphabetical), as every other key is equal too.")


def test_no_feasible_variant_names_the_closest_constraint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = write(
        tmp_path,
        fake_report("fast_lossy", fps=100, drop_pp=2.0),
        fake_report("almost", fps=28, drop_pp=0.3),
        fake_report("hopeless", fps=5, drop_pp=5.0),
    )
    result = run_json([*paths, "--min-fps", "30", "--max-miou-drop", "1.0"], capsys)
    decision = result["decision"]
    assert decision["best"] is None
    assert decision["summary"][0] == "No variant satisfies --min-fps 30 and --max-miou-drop 1."
    assert decision["closest"]["name"] == "almost"
    assert decision["closest"]["constraints"] == ["min_fps"]
    assert decision["closest"]["text"] == (
        "Closest to being met: --min-fps, by almost, which meets --max-miou-drop but reaches "
        "only 28.0 FPS (2.0 FPS short); relaxing --min-fps to 28 would admit it."
    )
    assert set(decision["lost"]) == {"fast_lossy", "almost", "hopeless"}
    assert "fails --min-fps 30" in decision["lost"]["hopeless"]
    assert "fails --max-miou-drop 1" in decision["lost"]["hopeless"]


def test_mixed_machines_are_refused_unless_allowed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = write(
        tmp_path,
        fake_report("on_xeon", fps=80, drop_pp=0.5),
        fake_report("on_epyc", fps=90, drop_pp=0.5, cpu="EPYC"),
        fake_report("four_threads", fps=95, drop_pp=0.5, threads=4),
    )
    with pytest.raises(SystemExit) as exc:
        main(["compare", *paths])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "measured on different machines, CPU ISA classes, runtimes or thread counts" in err
    assert "on_epyc: EPYC (ISA vnni), 2 threads" in err and "--allow-mixed" in err
    assert "Traceback" not in err
    other_runtime = write(
        tmp_path / "rt",
        fake_report("ort", fps=80, drop_pp=0.5),
        fake_report("ov", fps=90, drop_pp=0.5, runtime="openvino 2026.5.0 CPU"),
    )
    with pytest.raises(CmsnetError, match=r"openvino 2026\.5\.0 CPU"):
        compare(other_runtime)
    # one CPU model name, two ISA classes (KVM names EPYCs with and without VNNI alike): the
    # same INT8 file computes different numbers on them, so they are not ranked together
    other_isa = write(
        tmp_path / "isa",
        fake_report("epyc_zen4", fps=80, drop_pp=0.5, cpu="AMD EPYC", isa="vnni"),
        fake_report("epyc_zen2", fps=90, drop_pp=0.5, cpu="AMD EPYC", isa="avx2"),
    )
    with pytest.raises(CmsnetError, match=r"epyc_zen2: AMD EPYC \(ISA avx2\)"):
        compare(other_isa)
    result = compare(paths, allow_mixed=True)
    assert result["decision"]["best"] == "four_threads"
    assert any(n.startswith("MIXED MEASUREMENTS") for n in result["notes"])


def test_bench_json_matched_by_sha256_replaces_latency(tmp_path: Path) -> None:
    slow_here = fake_report("int8", fps=20, drop_pp=0.6)
    fast_here = fake_report("fp16", fps=60, drop_pp=0.1)
    paths = write(tmp_path, slow_here, fast_here)
    benches = [
        fake_bench(tmp_path, "int8", "sha-int8", fps=45.0),
        fake_bench(tmp_path, "fp16", "sha-fp16", fps=15.0),
        fake_bench(tmp_path, "stray", "sha-of-nothing", fps=999.0),
    ]
    result = compare([*paths, *benches], Constraints(min_fps=30))
    rows = {r["name"]: r for r in result["rows"]}
    assert rows["int8"]["fps_1"] == pytest.approx(45.0, rel=1e-3)
    assert rows["int8"]["measured_on"] == "Cortex-A78AE (aarch64, orin)"
    assert rows["int8"]["machine"]["runtime"].startswith("onnxruntime 1.20.0")
    assert rows["int8"]["fps_4"] is None  # the bench timed batch 1 only
    assert result["decision"]["best"] == "int8"  # on the target int8 is the fast one
    assert "fails --min-fps 30: 15.0 FPS" in result["decision"]["lost"]["fp16"]
    assert "measured on Cortex-A78AE" in result["decision"]["summary"][0]
    assert any("matches no report; ignored" in n for n in result["notes"])
    # one artefact benched on the target, the other not: two machines, refused
    with pytest.raises(CmsnetError, match="different machines"):
        compare([*paths, benches[0]])
    with pytest.raises(CmsnetError, match="two bench files for the same artefact"):
        compare([*paths, benches[0], fake_bench(tmp_path, "again", "sha-int8", fps=44)])


def _expected_cells(fps: float, drop_pp: float) -> list[str]:
    """A fake_report's comparison cells from the params to the speedup, from its inputs alone:
    batch-4 FPS is 1.5× batch 1, the timed runs spread ±1 % (std 1.0 %), the speedup fps / 10,
    the worst condition night at twice the drop."""
    return [
        "CM3", "fuse_bn → export → quantize", "int8", "2,144,586", "0.188",
        f"{8_000_000 / 2**20:.1f}", f"{60 - drop_pp:.2f}", f"+{drop_pp:.2f} pp",
        f"night +{2 * drop_pp:.2f} pp", f"{fps:.1f}", f"{1.5 * fps:.1f}", "1.0",
        f"×{fps / 10:.2f}",
    ]  # fmt: skip


def test_markdown_and_html_outputs(tmp_path: Path) -> None:
    variants = {"a": (100.0, 2.0), "b": (80.0, 0.5)}  # name: (fps, drop_pp)
    write(tmp_path, *(fake_report(n, fps=f, drop_pp=d) for n, (f, d) in variants.items()))
    md, page = tmp_path / "cmp.md", tmp_path / "cmp.html"
    main(["compare", str(tmp_path), "--max-miou-drop", "1", "--md", str(md), "--html", str(page)])
    text = md.read_text()
    assert "- **a**: fails --max-miou-drop 1" in text
    html = page.read_text()
    cells = {name: _expected_cells(*inputs) for name, inputs in variants.items()}
    for name, want in cells.items():
        assert f"| {name} | {' | '.join(want)} |" in text
    rows = html_table(html, COMPARE_HEADER)
    assert {r[0]: r[1:-2] for r in rows} == cells
    assert html.startswith("<!DOCTYPE html>") and "<svg" in html
    assert 'class="best pareto"' in html
    for external in ('src="http', 'href="http', "url(http", "@import"):
        assert external not in html


def test_unreadable_inputs_are_user_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CmsnetError, match="cannot read JSON") as exc:
        compare([bad])
    assert str(bad) in str(exc.value)
    other = tmp_path / "other.json"
    other.write_text("{}")
    with pytest.raises(CmsnetError, match=r"neither a report\.json"):
        compare([other])
    (tmp_path / "empty").mkdir()
    with pytest.raises(CmsnetError, match=r"folder holds no report\.json"):
        compare([tmp_path / "empty"])


@given(
    st.lists(
        st.tuples(st.floats(1, 200, allow_nan=False), st.floats(0, 1, allow_nan=False)),
        min_size=1,
        max_size=8,
    )
)
def test_pareto_front_is_exactly_the_undominated_rows(points: list[tuple[float, float]]) -> None:
    rows = [{"name": f"v{i}", "fps_1": fps, "miou": miou} for i, (fps, miou) in enumerate(points)]
    mark_pareto(rows)
    for r in rows:
        beaten = any(
            o is not r
            and o["fps_1"] >= r["fps_1"]
            and o["miou"] >= r["miou"]
            and (o["fps_1"], o["miou"]) != (r["fps_1"], r["miou"])
            for o in rows
        )
        assert r["pareto"] is (not beaten)
    assert any(r["pareto"] for r in rows)
    best = max(rows, key=lambda r: (r["fps_1"], r["miou"]))
    assert best["pareto"]


def test_closest_variant_may_fail_both_constraints(tmp_path: Path) -> None:
    paths = write(
        tmp_path,
        fake_report("near", fps=29, drop_pp=1.2),
        fake_report("far", fps=10, drop_pp=0.1),
    )
    decision = compare(paths, Constraints(min_fps=30, max_miou_drop=1.0))["decision"]
    assert decision["closest"]["name"] == "near"
    assert decision["closest"]["constraints"] == ["min_fps", "max_miou_drop"]
    assert decision["closest"]["text"] == (
        "Closest to being met: --min-fps and --max-miou-drop, by near, which reaches only "
        "29.0 FPS (1.0 FPS short) and drops 1.20 pp (0.20 pp over); relaxing --min-fps to 29 "
        "and --max-miou-drop to 1.2 would admit it."
    )
