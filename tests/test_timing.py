"""The stop rule: interleaved blocks, the median interval, and when timing stops.

The loop is driven by a fake clock (each call advances it by a seeded draw), so what the rule does
is tested exactly and at no cost; the recipe and ``bench`` tests time real graphs at tiny size.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import FakeClock, write_recipe

from cmsnet_export import bench
from cmsnet_export.bench import BLOCK, MIN_BLOCKS, StopRule, block_bootstrap, time_blocks
from cmsnet_export.cli import main
from cmsnet_export.errors import CmsnetError


def test_timing_stops_once_the_speedup_interval_is_tight(clock: FakeClock) -> None:
    rule = StopRule(ci=0.95, rel_halfwidth=0.03, min_runs=30)
    runs = [clock.runtime(40, 0.05, 1), clock.runtime(10, 0.05, 2)]
    samples, (record,) = time_blocks(runs, iterations=500, warmup=2, stop=rule)
    assert record["stopped_by"] == "interval"
    assert BLOCK * MIN_BLOCKS <= record["runs"] < 500 and record["runs"] % BLOCK == 0
    assert len(samples[0]) == len(samples[1]) == record["runs"]
    low, high = record["interval"]
    assert low <= 4.0 <= high and record["estimate"] == pytest.approx(4.0, rel=0.03)
    assert max(record["estimate"] - low, high - record["estimate"]) <= 0.03 * record["estimate"]
    assert record["confidence"] == 0.95 and record["blocks"] == record["runs"] // BLOCK
    assert record["rule"] == {"ci": 0.95, "rel_halfwidth": 0.03, "min_runs": 30}
    # the same draws capped one block earlier: the rule had not held yet (it stops at the first
    # block where it holds)
    _, (earlier,) = time_blocks(
        [clock.runtime(40, 0.05, 1), clock.runtime(10, 0.05, 2)],
        iterations=record["runs"] - BLOCK,
        warmup=2,
        stop=rule,
    )
    assert earlier["stopped_by"] == "count"


def test_a_noisier_machine_takes_more_runs_and_the_count_caps_them(clock: FakeClock) -> None:
    rule = StopRule(rel_halfwidth=0.03, min_runs=30)
    quiet = time_blocks([clock.runtime(40, 0.05, 1), clock.runtime(10, 0.05, 2)], 500, 0, rule)
    noisy = time_blocks([clock.runtime(40, 0.25, 1), clock.runtime(10, 0.25, 2)], 500, 0, rule)
    assert quiet[1][0]["runs"] < noisy[1][0]["runs"]
    _, (capped,) = time_blocks([clock.runtime(40, 0.6, 1), clock.runtime(10, 0.6, 2)], 60, 0, rule)
    assert capped["runs"] == 60 and capped["stopped_by"] == "count"


def test_without_a_rule_the_count_is_exact_and_the_interval_reported(clock: FakeClock) -> None:
    samples, (record,) = time_blocks(
        [clock.runtime(40, 0.05, 1), clock.runtime(10, 0.05, 2)], 103, 0, None
    )
    assert len(samples[0]) == len(samples[1]) == 103  # a last, shorter block
    assert record["rule"] is None and record["stopped_by"] == "count" and record["runs"] == 103
    assert record["interval"][0] <= record["estimate"] <= record["interval"][1]
    assert record["confidence"] == 0.95 and record["blocks"] == 21


def test_shared_drift_leaves_the_speedup_where_it_is(clock: FakeClock) -> None:
    """The machine slows both runtimes by 2× over the run; the blocks' ratio does not move, the
    pooled ratio of means of the two runtimes timed one after the other would."""
    runs = [clock.runtime(40, 0.02, 1, drift=0.01), clock.runtime(10, 0.02, 2, drift=0.01)]
    _, (record,) = time_blocks(runs, 100, 0, None)
    assert record["estimate"] == pytest.approx(4.0, rel=0.02)


def test_a_lone_runtime_stops_on_its_median_time(clock: FakeClock) -> None:
    (samples,), (record,) = time_blocks([clock.runtime(25, 0.03, 3)], 500, 0, StopRule())
    assert record["stopped_by"] == "interval" and len(samples) == record["runs"] < 500
    assert record["statistic"] == "median (ms)"
    assert record["estimate"] == pytest.approx(25, rel=0.03)


def test_the_block_bootstrap_covers_as_it_says() -> None:
    """At a fixed count (12 blocks), on skewed times with a true ratio of 4, the 95 % interval
    holds 4 about 95 % of the time; too few blocks give none."""
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(300):
        ref, art = (ms * rng.lognormal(0.0, 0.3, (12, BLOCK)) for ms in (40, 10))
        ((low, high),) = block_bootstrap([ref, art], 0.95) or [(0.0, 0.0)]
        hits += low <= 4.0 <= high
    assert 0.9 <= hits / 300 <= 0.99
    assert block_bootstrap([np.ones((5, BLOCK)), np.ones((5, BLOCK))], 0.95) is None


def test_the_interval_where_timing_stopped_still_covers(clock: FakeClock) -> None:
    """Stopping once the interval is narrow (not at a fixed count) keeps it about honest: over
    200 seeded runs of the default rule the interval it stopped at holds the true speedup (4) in
    about 92 % (bench.MIN_BLOCKS), for a nominal 95 %."""
    hits = 0
    for seed in range(200):
        runs = [clock.runtime(40, 0.05, 2 * seed), clock.runtime(10, 0.05, 2 * seed + 1)]
        _, (record,) = time_blocks(runs, 500, 0, StopRule())
        assert record["stopped_by"] == "interval"
        hits += record["interval"][0] <= 4.0 <= record["interval"][1]
    assert hits / 200 >= 0.88


def test_a_bad_rule_is_refused() -> None:
    for bad in ({"ci": 1.0}, {"rel_halfwidth": 0.0}, {"min_runs": 0}):
        with pytest.raises(ValueError):
            StopRule(**bad)
    with pytest.raises(CmsnetError, match="--stop-ci"):
        bench.stop_rule(1.5, 0.03, 30, True)


def test_the_report_says_how_timing_stopped(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    steps = (
        "  - remove: {softmax: argmax, dropout: true}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"
    )
    recipe = write_recipe(tmp_path / "timed.yaml", tiny_checkpoint, tiny_data, steps)
    text = recipe.read_text().replace(
        "latency: {iterations: 3,",
        "latency: {stop: {ci: 0.9, rel_halfwidth: 0.5, min_runs: 10}, iterations: 200,",
    )
    recipe.write_text(text)
    main([str(recipe), "--out", str(tmp_path / "out")])
    folder = tmp_path / "out" / "timed"
    report = json.loads((folder / "report.json").read_text())
    record = report["latency"]["speedup"]["1"]
    # ±50 % holds about as soon as there are enough blocks: at least 10 runs, but 10 blocks
    assert record["stopped_by"] == "interval" and BLOCK * MIN_BLOCKS <= record["runs"] < 200
    assert record["rule"] == {"ci": 0.9, "rel_halfwidth": 0.5, "min_runs": 10}
    assert report["latency"]["artifact"]["1"]["iterations"] == record["runs"]
    # the headline is PyTorch's median over the file's, from the runs the report keeps (rounded
    # to 3 decimals of a ms there), with each runtime where it belongs
    timed = {who: report["latency"][who]["1"] for who in ("reference", "artifact")}
    assert all(len(t["samples_ms"]) == record["runs"] for t in timed.values())
    medians = {who: float(np.median(t["samples_ms"])) for who, t in timed.items()}
    assert report["speedup"] == pytest.approx(medians["reference"] / medians["artifact"], rel=2e-3)
    assert timed["reference"]["runtime"].startswith("pytorch")
    assert timed["artifact"]["runtime"].startswith("onnxruntime")
    assert report["recipe"]["report"]["latency"]["stop"]["ci"] == 0.9
    line = (
        f"{record['runs']} runs of each of at most 200, stopped by the rule "
        "(90 % interval within ±50.0 %, at least 10 runs)"
    )
    assert line in (folder / "report.md").read_text()
    assert line in (folder / "report.html").read_text()
    low, high = record["interval"]
    assert f"[{low:.2f}, {high:.2f}]" in (folder / "report.md").read_text()


def test_bench_stops_and_says_so(tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path) -> None:
    steps = "  - remove: {softmax: argmax}\n  - export: {opset: 17}\n"
    recipe = write_recipe(tmp_path / "timed.yaml", tiny_checkpoint, tiny_data, steps)
    main([str(recipe), "--out", str(tmp_path / "out")])
    folder = tmp_path / "out" / "timed"
    out = tmp_path / "bench.json"
    main(["bench", str(folder / "model.onnx"), "--batches", "1", "--threads", "1",
          "--iterations", "400", "--stop-halfwidth", "0.5", "--min-runs", "10",
          "--out", str(out)])  # fmt: skip
    result = json.loads(out.read_text())
    timing = result["latency"]["1"]["timing"]
    assert result["stop"] == {"ci": 0.95, "rel_halfwidth": 0.5, "min_runs": 10}
    assert timing["stopped_by"] == "interval" and BLOCK * MIN_BLOCKS <= timing["runs"] < 400
    assert result["latency"]["1"]["iterations"] == timing["runs"]
    main(["bench", str(folder / "model.onnx"), "--batches", "1", "--threads", "1",
          "--iterations", "7", "--no-stop", "--out", str(out)])  # fmt: skip
    fixed = json.loads(out.read_text())
    assert fixed["stop"] is None and fixed["latency"]["1"]["iterations"] == 7
