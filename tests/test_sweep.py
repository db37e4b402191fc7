"""``cmsnet-export sweep`` on a local two-CPU Ray, at the small input of the other end-to-end tests.

One Ray instance serves the module (its start-up is the slow part). The first sweep has three
variants sharing one FP32 export, one of them failing on purpose (an accuracy budget no int8
graph can meet); a rerun of it and a sweep killed mid-way reuse that output folder.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import onnx
import pytest
import ray
from conftest import sensitive_cm3, write_recipe

from cmsnet_export.artefact_metadata import read_metadata
from cmsnet_export.bench import sha256
from cmsnet_export.checkpoint import save_checkpoint
from cmsnet_export.cli import main

EXACT = (
    "    - remove: {softmax: argmax, dropout: true}\n    - fuse_bn: {}\n    - export: {opset: 17}\n"
)
QUANTIZE = """
  steps.quantize:
    fp32: null
    int8: {calibration: {frames: 4}}
    impossible: {calibration: {frames: 4}, accuracy: {max_miou_drop: 100.0, min_pixel_agreement: 1.0, max_excluded: 0}}
"""


def write_sweep(path: Path, checkpoint: Path, data: Path, axes: str) -> Path:
    path.write_text(
        f"""name: {path.stem}
base:
  name: tiny
  model: {{checkpoint: {checkpoint}}}
  data: {{root: {data}, eval_split: test}}
  steps:
{EXACT}  report:
    latency: {{iterations: 3, warmup: 1, batches: [1], threads: 1}}
    examples: 2
axes:{axes}"""
    )
    return path


@pytest.fixture(scope="module")
def cluster() -> str:
    """A local Ray with two CPUs for the whole module; its address, for a second driver."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def setup(tiny_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("sweep")
    checkpoint = save_checkpoint(sensitive_cm3(), base / "cm3.safetensors")
    return {
        "base": base,
        "out": base / "out",
        "sweep": write_sweep(base / "three.yaml", checkpoint, tiny_data, QUANTIZE),
        "checkpoint": checkpoint,
        "data": tiny_data,
    }


def _sweep(path: Path, out: Path, *extra: str) -> tuple[int, dict]:
    try:
        main(["sweep", str(path), "--out", str(out), *extra])
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, json.loads((out / f"sweep-{path.stem}" / "sweep.json").read_text())


@pytest.fixture(scope="module")
def first(cluster: str, setup: dict[str, Path]) -> tuple[int, dict]:
    return _sweep(setup["sweep"], setup["out"], "--max-miou-drop", "100")


def _variants(summary: dict) -> dict[str, dict]:
    return {v["name"]: v for v in summary["variants"]}


def test_a_failing_variant_is_reported_and_the_others_finish(first, setup) -> None:
    code, summary = first
    variants = _variants(summary)
    assert code == 1
    assert {n: v["status"] for n, v in variants.items()} == {
        "tiny_fp32": "finished",
        "tiny_int8": "finished",
        "tiny_impossible": "failed",
    }
    error = variants["tiny_impossible"]["error"]
    assert "tiny_impossible.yaml" in error and "pixel agreement" in error
    out = setup["out"]
    # each finished variant's folder is its own recipe's artefact, as a plain run writes it
    for name, artefact in (("tiny_fp32", "model.onnx"), ("tiny_int8", "model.int8.onnx")):
        report = json.loads((out / name / "report.json").read_text())
        assert report["name"] == name and report["artifact"] == artefact
        assert report["files"][artefact]["sha256"] == sha256(out / name / artefact)
        meta = read_metadata(out / name / artefact)
        assert meta is not None and meta.recipe is not None and meta.recipe.name == name
    assert read_metadata(out / "tiny_int8" / "model.int8.onnx").precision == "int8"  # type: ignore[union-attr]
    assert not (out / "tiny_impossible").exists()
    assert "tiny_impossible | failed" in (out / "sweep-three" / "sweep.md").read_text()


def test_the_pick_is_the_one_compare_gives(
    first, setup, capsys: pytest.CaptureFixture[str]
) -> None:
    _, summary = first
    out = setup["out"]
    capsys.readouterr()
    main(["compare", str(out / "tiny_fp32"), str(out / "tiny_int8"), "--max-miou-drop", "100",
          "--json"])  # fmt: skip
    expected = json.loads(capsys.readouterr().out)
    got = summary["compare"]
    assert [r["name"] for r in got["rows"]] == [r["name"] for r in expected["rows"]]
    assert [r["fps_1"] for r in got["rows"]] == [r["fps_1"] for r in expected["rows"]]
    assert got["decision"]["best"] == expected["decision"]["best"] is not None
    html = (out / "sweep-three" / "sweep.html").read_text()
    assert "<svg" in html and "int8 (" in html and "fp32 (" in html  # a marker per precision
    svg = (out / "sweep-three" / "pareto.svg").read_text()
    assert svg.lstrip().startswith(("<?xml", "<svg")) and "int8 (" in svg and "fp32 (" in svg


def test_the_pick_under_a_constraint_that_binds(first, setup) -> None:
    """--max-condition-drop between the two variants' worst condition drops: the one above it
    loses for that reason, with its numbers, and the other is the pick (a rerun skips the
    finished variants, so only the comparison is made again)."""
    out = setup["out"]
    worst = {}
    for name in ("tiny_fp32", "tiny_int8"):
        drops = json.loads((out / name / "report.json").read_text())["accuracy"][
            "per_condition_drop_pp"
        ]
        tag = max(sorted(drops), key=lambda t: drops[t])
        worst[name] = (tag, drops[tag])
    (lose, (tag, drop)), (win, (_, other)) = sorted(worst.items(), key=lambda w: -w[1][1])
    assert drop > other, worst
    limit = round((drop + other) / 2, 4)
    _, summary = _sweep(setup["sweep"], out, "--max-condition-drop", str(limit))
    decision = summary["compare"]["decision"]
    assert decision["constraints"]["max_condition_drop"] == limit
    assert decision["best"] == win
    assert decision["lost"][lose].startswith(
        f"fails --max-condition-drop {limit:g}: drops {drop:.2f} pp in {tag} "
        f"({drop - limit:.2f} pp over"
    )
    assert (
        f"**{lose}**: fails --max-condition-drop" in (out / "sweep-three" / "sweep.md").read_text()
    )


def test_the_shared_export_is_built_once(first, setup) -> None:
    _, summary = first
    (export,) = summary["exports"]
    assert export["status"] == "built" and len(export["used_by"]) == 3
    assert len(export["reused_by"]) == 2 and export["built_for"] not in export["reused_by"]
    logs = (setup["out"] / "sweep-three" / "logs").glob("*.log")
    exported = sum(len(re.findall(r"step 3/\d: export", log.read_text())) for log in logs)
    assert exported == 1
    # on disk: the export's files were last written before any build began (a build that
    # re-exported, logging nothing, would rewrite them while it runs)
    builds = [p["start"] for v in summary["variants"] for p in v["phases"] if p["phase"] == "build"]
    files = _export_files(setup["out"], export["key"])
    assert len(builds) == 3 and "model.onnx" in files
    for name, (_, mtime_ns) in files.items():
        assert mtime_ns / 1e9 < min(builds), name
    reports = [
        json.loads((setup["out"] / n / "report.json").read_text())
        for n in ("tiny_fp32", "tiny_int8")
    ]
    assert reports[0]["steps"][:3] == reports[1]["steps"][:3]
    graphs = [_graph(setup["out"] / n / "model.onnx") for n in ("tiny_fp32", "tiny_int8")]
    assert graphs[0] == graphs[1]  # the same export (each file's metadata names its own recipe)
    assert all(any("shared FP32 export" in n for n in r["notes"]) for r in reports)


def _export_files(out: Path, key: str) -> dict[str, tuple[int, int]]:
    """Each file of the shared export's folder: its inode and mtime (ns), as the filesystem says."""
    folder = out / ".sweep" / "exports" / key
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in folder.iterdir()}


def _graph(path: Path) -> bytes:
    model = onnx.load(str(path))
    del model.metadata_props[:]
    return model.SerializeToString()


def _overlap(a: dict, b: dict) -> bool:
    return a["node"] == b["node"] and a["start"] < b["end"] and b["start"] < a["end"]


def test_timing_never_overlaps_other_work(first) -> None:
    _, summary = first
    phases = [p for v in summary["variants"] for p in v["phases"]]
    phases += [e["phase"] for e in summary["exports"] if e["phase"]]
    timings = [p for p in phases if p["phase"] == "timing"]
    assert len(timings) == 2 and len([p for p in phases if p["phase"] == "build"]) == 3
    for t in timings:
        assert not [p for p in phases if p is not t and _overlap(t, p)]
    # a built variant is timed before the next build starts (two builds fit the two CPUs; the
    # third waits), so finished variants publish as the sweep goes
    builds = sorted(p["start"] for p in phases if p["phase"] == "build")
    assert min(t["start"] for t in timings) < builds[-1]


def test_a_rerun_skips_finished_variants(first, setup) -> None:
    out = setup["out"]
    before = {n: (out / n / "report.json").stat().st_mtime_ns for n in ("tiny_fp32", "tiny_int8")}
    (key,) = [e["key"] for e in first[1]["exports"]]
    export_before = _export_files(out, key)
    code, summary = _sweep(setup["sweep"], out)
    variants = _variants(summary)
    assert code == 1 and variants["tiny_impossible"]["status"] == "failed"
    for name, mtime in before.items():
        assert variants[name]["status"] == "skipped" and not variants[name]["phases"]
        assert (out / name / "report.json").stat().st_mtime_ns == mtime
    assert [e["status"] for e in summary["exports"]] == ["cached"]
    # the failed variant was built again from the cached export, which no one rewrote
    assert len(variants["tiny_impossible"]["phases"]) == 1
    assert _export_files(out, key) == export_before


def test_a_killed_sweep_resumes(cluster: str, first, setup) -> None:
    out = setup["out"]
    axes = "\n  steps.quantize:\n    q2: {calibration: {frames: 2}}\n    q3: {calibration: {frames: 3}}\n"
    sweep = write_sweep(setup["base"] / "killed.yaml", setup["checkpoint"], setup["data"], axes)
    env = {**os.environ, "CMSNET_QUIET": "1"}
    command = [sys.executable, "-m", "cmsnet_export", "sweep", str(sweep), "--out", str(out),
               "--address", cluster, "--max-parallel", "1"]  # fmt: skip
    driver = subprocess.Popen(
        command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    reports = [out / n / "report.json" for n in ("tiny_q2", "tiny_q3")]
    started = time.time()
    # a variant takes seconds on a quiet machine and minutes on a loaded one (seen: > 240 s)
    while not any(r.exists() for r in reports) and driver.poll() is None:
        assert time.time() - started < 600, "no variant published within 600 s"
        time.sleep(0.2)
    exited = driver.poll()
    driver.send_signal(signal.SIGKILL)
    driver.wait(timeout=60)
    done = [r for r in reports if r.exists()]
    assert exited is None, f"the driver ended by itself (exit {exited}) before the kill"
    assert len(done) == 1, "the kill came after both variants had finished"
    mtime = done[0].stat().st_mtime_ns
    code, summary = _sweep(sweep, out)
    statuses = {v["name"]: v["status"] for v in summary["variants"]}
    assert code == 0 and sorted(statuses.values()) == ["finished", "skipped"]
    assert statuses[done[0].parent.name] == "skipped" and done[0].stat().st_mtime_ns == mtime
    assert all(r.exists() for r in reports)
    assert not list((out / ".sweep" / "built").glob("*"))  # nothing left waiting for timing


def test_bad_variants_are_refused_before_anything_runs(setup) -> None:
    out = setup["base"] / "refused"
    # the base has no quantize step: an axis naming one of its fields is an error
    axes = "\n  steps.quantize.calibration.frames: [2, 3]\n  steps.quantize.per_channel: [true]\n"
    sweep = write_sweep(setup["base"] / "bad.yaml", setup["checkpoint"], setup["data"], axes)
    code, err = _refused(sweep, out)
    assert code == 2 and err.count("\n") == 1
    assert f"error: {sweep}: variant tiny_2_true: steps.quantize.calibration.frames: " in err
    # the recipe schema itself, on the variant it expands to
    axes = "\n  steps.quantize:\n    good: {calibration: {frames: 4}}\n    bad: {calibration: {frames: 0}}\n"
    sweep = write_sweep(setup["base"] / "bad.yaml", setup["checkpoint"], setup["data"], axes)
    code, err = _refused(sweep, out)
    assert code == 2 and err.count("\n") == 1
    assert f"error: {sweep}: variant tiny_bad: steps.3.quantize.calibration.frames" in err
    # CM3 weights under another arrangement's name: caught from the header, not in a Ray task
    axes = "\n  model.arrangement: [CM3, CM5]\n"
    sweep = write_sweep(setup["base"] / "bad.yaml", setup["checkpoint"], setup["data"], axes)
    code, err = _refused(sweep, out)
    assert code == 2 and err.count("\n") == 1
    assert "variant tiny_CM5: model.arrangement is CM5, but" in err and "holds CM3" in err
    assert not out.exists()


def _refused(sweep: Path, out: Path, *extra: str) -> tuple[int, str]:
    from cmsnet_export.progress import console

    with console.capture() as captured:
        try:
            main(["sweep", str(sweep), "--out", str(out), *extra])
            code = 0
        except SystemExit as exc:
            code = int(exc.code or 0)
    return code, captured.get()


def test_the_export_key_follows_what_the_export_depends_on(setup, monkeypatch) -> None:
    """The shared FP32 export is reused only when nothing it was built from changed: the data
    (and, for the built-in sample, the generator), the seed, the threads, the package version;
    the steps after the export (what variants differ in) do not count."""
    from cmsnet_export.recipe import load_recipe
    from cmsnet_export.sweep import exports

    steps = EXACT.replace("    - ", "  - ")
    plain = write_recipe(setup["base"] / "key.yaml", setup["checkpoint"], setup["data"], steps)
    recipe = load_recipe(plain)[0]
    key = exports.prefix_key(recipe)
    assert exports.prefix_key(load_recipe(plain)[0]) == key  # stable across loads

    def changed(**updates: object) -> str:
        return exports.prefix_key(recipe.model_copy(deep=True, update=updates))

    assert changed(data=recipe.data.model_copy(update={"eval_frames": 3})) != key
    assert changed(data=recipe.data.model_copy(update={"root": setup["base"]})) != key
    assert changed(seed=1) != key
    latency = recipe.report.latency.model_copy(update={"threads": 2})
    assert changed(report=recipe.report.model_copy(update={"latency": latency})) != key
    quantized = write_recipe(
        setup["base"] / "key_q.yaml", setup["checkpoint"], setup["data"],
        steps + "  - quantize: {calibration: {frames: 2}}\n",
    )  # fmt: skip
    assert exports.prefix_key(load_recipe(quantized)[0]) == key  # a step after the export
    with monkeypatch.context() as m:
        m.setattr(exports, "package_version", lambda: "0.0.0-other")
        assert exports.prefix_key(recipe) != key
    sample = recipe.model_copy(update={"data": recipe.data.model_copy(update={"root": None})})
    sample_key = exports.prefix_key(sample)
    monkeypatch.setattr(exports, "GENERATOR_VERSION", "another")
    assert exports.prefix_key(sample) != sample_key  # another generator: another sample
    assert exports.prefix_key(recipe) == key  # a real data root does not depend on it


def test_data_sets_every_variants_root(cluster: str, setup: dict[str, Path]) -> None:
    """``sweep --data ROOT`` as a recipe run's ``--data``: the base names a root that does not
    exist, the variant runs on ROOT, and its recipe file (what a rerun skips by) says so."""
    out = setup["base"] / "with-data"
    elsewhere = setup["base"] / "no-such-root"
    sweep = write_sweep(setup["base"] / "data.yaml", setup["checkpoint"], elsewhere,
                        "\n  steps.quantize:\n    fp32: null\n")  # fmt: skip
    code, summary = _sweep(sweep, out, "--data", str(setup["data"]))
    (variant,) = summary["variants"]
    assert code == 0 and variant["status"] == "finished", variant["error"]
    report = json.loads((out / "tiny_fp32" / "report.json").read_text())
    assert report["data"]["root"] == str(setup["data"].resolve())
    assert f"root: {setup['data'].resolve()}" in Path(variant["recipe"]).read_text()
    code, again = _sweep(sweep, out, "--data", str(setup["data"]))
    assert code == 0 and again["variants"][0]["status"] == "skipped"


def test_data_applies_to_listed_recipes_and_is_checked(setup: dict[str, Path]) -> None:
    from cmsnet_export.sweep import load_sweep

    recipe = setup["base"] / "listed.yaml"
    recipe.write_text(
        f"name: listed\nmodel: {{checkpoint: {setup['checkpoint'].name}}}\n"
        f"data: {{root: elsewhere}}\nsteps:\n{EXACT.replace('    -', '  -')}"
    )
    sweep = setup["base"] / "listed-sweep.yaml"
    sweep.write_text("name: listed-sweep\nrecipes: [listed.yaml]\n")
    out = setup["base"] / "listed-out"
    (plain,) = load_sweep(sweep, out).variants
    assert plain.path == recipe and plain.recipe.data.root == setup["base"] / "elsewhere"
    (variant,) = load_sweep(sweep, out, setup["data"]).variants
    assert variant.recipe.data.root == setup["data"].resolve()
    assert variant.recipe.model.checkpoint == setup["checkpoint"]  # relative to listed.yaml
    assert variant.path.parent == out / "sweep-listed-sweep" / "recipes"
    assert variant.sha256 != plain.sha256
    code, err = _refused(sweep, out, "--data", str(setup["base"] / "missing"))
    assert code == 2 and err.count("\n") == 1
    assert "--data: Kamino root does not exist" in err and str(setup["base"] / "missing") in err
    assert not out.exists()


def test_a_staged_build_reads_back_as_it_was_kept(setup: dict[str, Path], tmp_path: Path) -> None:
    """What a killed driver leaves for the next one: the build's report, frames and labels, and
    its folder as the build left it (a report a killed timing half-wrote is not part of it)."""
    import numpy as np

    from cmsnet_export.pipeline.build import Built
    from cmsnet_export.recipe import load_recipe
    from cmsnet_export.sweep import staged

    recipe_path = tmp_path / "r.yaml"
    recipe_path.write_text(
        f"name: r\nmodel: {{checkpoint: {setup['checkpoint']}}}\nsteps:\n  - export: {{}}\n"
    )
    recipe, sha = load_recipe(recipe_path)
    folder = staged.staged_folder(tmp_path / ".sweep", "r")
    work = staged.work_folder(folder)
    work.mkdir(parents=True)
    (work / "model.onnx").write_bytes(b"onnx")
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 5, (2, 6, 8), dtype=np.uint8)
    built = Built(
        recipe, work, work / "model.onnx", {"name": "r", "notes": ["n"]},
        {"reference": list(labels), "artifact": list(labels[::-1])},
        rng.integers(0, 256, (2, 6, 8, 3), dtype=np.uint8), labels, 12.5, 300.0,
    )  # fmt: skip
    assert staged.record(folder) is None  # not finished until its record is written
    staged.save(built, folder, recipe_path, {"recipe_sha256": sha, "export": "key"})
    (work / "report.md").write_text("half")
    back = staged.load(folder)
    assert (staged.record(folder) or {}).get("export") == "key"
    assert back.report == built.report and back.artifact == built.artifact
    assert (back.seconds, back.peak_rss_mb) == (12.5, 300.0)
    assert np.array_equal(back.images, built.images) and np.array_equal(back.labels, labels)
    assert all(
        np.array_equal(a, b)
        for n in ("reference", "artifact")
        for a, b in zip(back.predictions[n], built.predictions[n], strict=True)
    )
    assert sorted(p.name for p in work.iterdir()) == ["model.onnx"]
    recipe_path.write_text(recipe_path.read_text() + "seed: 1\n")
    with pytest.raises(ValueError, match="changed since it was built"):
        staged.load(folder)
