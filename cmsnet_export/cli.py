"""The ``cmsnet-export`` command.

``cmsnet-export RECIPE.yaml`` runs a recipe (shorthand for ``cmsnet-export run RECIPE.yaml``); the
other commands inspect arrangements, generate data, train, evaluate and compare. Every expected
failure is a :class:`CmsnetError`, printed as one line with a non-zero exit.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table
from typer import _click as click

from .errors import CmsnetError
from .progress import console

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Compress and export CMSNet off-road segmentation networks; `cmsnet-export RECIPE.yaml`.",
    pretty_exceptions_enable=False,
)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected HxW such as 483x769, got {text!r}") from None
    if h < 16 or w < 16:
        raise typer.BadParameter("input must be at least 16x16")
    return h, w


def say(message: str) -> None:
    console.print(message, highlight=False, soft_wrap=True)


# An ONNX file without cmsnet-export metadata says nothing about its preprocessing or classes:
# these two options stand in for it (they never override an artefact's own metadata).
InputFormatOption = Annotated[
    str | None,
    typer.Option(
        "--input-format",
        help="ONNX without cmsnet metadata only: float_nchw (x/127.5-1) | uint8_nhwc",
    ),
]
ClassesOption = Annotated[
    str | None,
    typer.Option(help="ONNX without cmsnet metadata only: class names, comma-separated"),
]


def _metadata(path: Path, input_format: str | None, classes: str | None) -> Any:
    """The artefact's metadata (or the options standing in for it); ``None`` for a checkpoint."""
    from .artefact_metadata import parse_classes, resolve_metadata

    if path.suffix != ".onnx":
        return None
    if input_format not in (None, "float_nchw", "uint8_nhwc"):
        raise CmsnetError(
            f"--input-format: expected float_nchw or uint8_nhwc, got {input_format!r}"
        )
    return resolve_metadata(path, input_format, parse_classes(classes))  # type: ignore[arg-type]


@app.command()
def run(
    recipe: Annotated[Path, typer.Argument(help="recipe YAML")],
    data: Annotated[Path | None, typer.Option(help="Kamino root (overrides the recipe)")] = None,
    out: Annotated[Path | None, typer.Option(help="output folder (default ./artifacts)")] = None,
) -> None:
    """Run a recipe: steps → ONNX artefact → report in OUT/<recipe name>/."""
    from .pipeline import run_recipe

    folder = run_recipe(recipe, data_root=data, out_dir=out, log=say)
    say(f"[green]wrote {folder}[/green] (report.md, report.json)")
    md = folder / "report.md"
    if md.exists():
        say(md.read_text().split("\n\n")[1])


@app.command()
def sweep(
    sweep_file: Annotated[
        Path, typer.Argument(help="sweep YAML (a base recipe + axes, or recipes)")
    ],
    address: Annotated[str | None, typer.Option(help="Ray cluster: auto | ray://host:port")] = None,
    out: Annotated[Path | None, typer.Option(help="output folder (default ./artifacts)")] = None,
    max_parallel: Annotated[int | None, typer.Option("--max-parallel", min=1)] = None,
    min_fps: Annotated[float | None, typer.Option("--min-fps")] = None,
    max_miou_drop: Annotated[float | None, typer.Option("--max-miou-drop")] = None,
    allow_mixed: Annotated[bool, typer.Option("--allow-mixed")] = False,
) -> None:
    """Every variant of a sweep on Ray (local by default); one compare table, Pareto plot, pick."""
    from .sweep import run_sweep, summary_lines

    result = run_sweep(
        sweep_file, out, address, max_parallel, min_fps, max_miou_drop, allow_mixed, say
    )
    for line in summary_lines(result):
        say(line)
    if result["counts"]["failed"]:
        raise typer.Exit(1)


@app.command()
def info(
    arrangement: Annotated[str, typer.Argument(help="CM0 … CM8")],
    classes: Annotated[int, typer.Option("--classes", min=2)] = 10,
    input: Annotated[str, typer.Option("--input", help="HxW")] = "483x769",
    as_json: Annotated[bool, typer.Option("--json", help="one JSON object")] = False,
) -> None:
    """Parameters (PyTorch and Keras-style), conv MACs, output stride and the layer table."""
    from .info import describe

    d = describe(arrangement, classes, _size(input))
    if as_json:
        typer.echo(json.dumps(d))
        return
    table = Table(title=f"{d['arrangement']} at {input}, {classes} classes")
    for col in ("layer", "kind", "in", "out", "params", "MMACs"):
        table.add_column(col, justify="right" if col in ("params", "MMACs") else "left")
    for row in d["layers"]:
        table.add_row(
            row["name"],
            row["kind"],
            "×".join(map(str, row["in_shape"])),
            "×".join(map(str, row["out_shape"])),
            f"{row['params']:,}",
            f"{row['macs'] / 1e6:.1f}",
        )
    console.print(table)
    say(
        f"{d['arrangement']}: OS{d['output_stride']} {d['pyramid'].upper()}"
        f"{' + shortcut' if d['shortcut'] else ''}; params {d['params']:,} (PyTorch), "
        f"{d['params_keras']:,} (Keras-style, as in the thesis); {d['macs'] / 1e9:.3f} GMACs"
    )


@app.command()
def synth(
    out_dir: Annotated[Path, typer.Argument(help="folder to write the Kamino-format tree into")],
    frames: Annotated[int, typer.Option(min=1)] = 200,
    seed: Annotated[int, typer.Option()] = 0,
    size: Annotated[str, typer.Option(help="frame HxW")] = "1208x1920",
) -> None:
    """Generate Kamino-format scenes (LabelMe JSON with embedded JPEG, layout, manifest)."""
    from .data.synth import generate

    root = generate(out_dir, frames=frames, seed=seed, size=_size(size))
    say(f"wrote {frames} frames to {root}")


@app.command()
def train(
    config: Annotated[Path, typer.Argument(help="training YAML")],
    max_steps: Annotated[int | None, typer.Option(help="stop after this step (resumable)")] = None,
) -> None:
    """Train an arrangement on a Kamino root's train split (CPU), resumable; writes safetensors."""
    from .train import load_train_config
    from .train import train as run_training

    cfg = load_train_config(config)
    result = run_training(cfg, max_steps=max_steps, log=say)
    if result["finished"]:
        test = result["metrics"]["test"]
        say(f"[green]wrote {cfg.output}[/green]: test mIoU {100 * (test['miou'] or 0):.1f} %")


@app.command("import-keras")
def import_keras_(
    weights: Annotated[Path, typer.Argument(help="Keras weights: .h5/.hdf5, .weights.h5, .keras")],
    arrangement: Annotated[str, typer.Option("--arrangement", help="CM0 … CM8")],
    out: Annotated[Path, typer.Option("--out", help="checkpoint to write (.safetensors)")],
    classes: Annotated[
        int | None, typer.Option("--classes", min=2, help="expected classes (the file says)")
    ] = None,
    input: Annotated[
        str, typer.Option("--input", help="HxW the network runs at (TensorFlow's padding follows)")
    ] = "483x769",
) -> None:
    """Keras/TensorFlow CMSNet weights → a checkpoint (+ sidecar with provenance), no TensorFlow."""
    from .checkpoint import save_checkpoint
    from .keras_import import import_keras

    if out.suffix != ".safetensors":
        raise CmsnetError("--out must end in .safetensors", out)
    ckpt = import_keras(weights, arrangement, classes, _size(input))
    save_checkpoint(ckpt.model, out, ckpt.class_names, ckpt.meta)
    prov = ckpt.meta["provenance"]
    say(
        f"[green]wrote {out}[/green]: {ckpt.config.name}, {ckpt.config.num_classes} classes at "
        f"{input}, {len(prov['layer_map'])} variables from {prov['format']} "
        f"(Keras {prov['keras_version'] or 'version not recorded'}), "
        f"{ckpt.config.padding} padding, {ckpt.config.dilation} dilation"
    )


@app.command("eval")
def eval_(
    model: Annotated[Path, typer.Argument(help="checkpoint (.safetensors) or ONNX file")],
    data: Annotated[
        Path | None, typer.Option(help="Kamino root (default: built-in sample)")
    ] = None,
    split: Annotated[str, typer.Option()] = "test",
    frames: Annotated[int | None, typer.Option(min=1, help="at most this many frames")] = None,
    input: Annotated[str | None, typer.Option("--input", help="HxW (ONNX: from the graph)")] = None,
    strict: Annotated[bool, typer.Option(help="a corrupt frame is an error")] = False,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    input_format: InputFormatOption = None,
    classes: ClassesOption = None,
) -> None:
    """Every metric per class, overall and per condition, on a split of a Kamino tree."""
    from .evaluate_cli import evaluate_model

    metadata = _metadata(model, input_format, classes) if model.is_file() else None
    result = evaluate_model(
        model, data, split, frames, _size(input) if input else None, strict, say, metadata
    )
    if as_json:
        typer.echo(json.dumps(result))
        return
    from .evaluate_cli import print_evaluation

    print_evaluation(result, console)


# --- comparison, checking and benchmarking commands (issue 6) start ---
@app.command()
def compare(
    reports: Annotated[
        list[Path],
        typer.Argument(help="report.json files or their folders, and bench JSON files"),
    ],
    min_fps: Annotated[
        float | None, typer.Option("--min-fps", help="at least this FPS at batch 1")
    ] = None,
    max_miou_drop: Annotated[
        float | None, typer.Option("--max-miou-drop", help="at most this mIoU drop (pp)")
    ] = None,
    sort: Annotated[
        str, typer.Option(help="fps | miou | drop | size | macs | params | speedup")
    ] = "fps",
    md: Annotated[
        Path | None, typer.Option("--md", help="write the comparison as Markdown")
    ] = None,
    html: Annotated[Path | None, typer.Option("--html", help="write a self-contained page")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="one JSON object on stdout")] = False,
    allow_mixed: Annotated[
        bool, typer.Option("--allow-mixed", help="rank reports timed on different machines")
    ] = False,
) -> None:
    """One table of every artefact, the Pareto front, and the best variant under constraints."""
    from rich import box

    from .report.compare import compare as run_compare
    from .report.compare import render_markdown
    from .report.html import compare_table_rows, render_compare_html

    result = run_compare(reports, min_fps, max_miou_drop, sort, allow_mixed)
    if md is not None:
        md.write_text(render_markdown(result), encoding="utf-8")
    if html is not None:
        html.write_text(
            render_compare_html(result["rows"], result["decision"], notes=result["notes"]),
            encoding="utf-8",
        )
    if as_json:
        typer.echo(json.dumps(result))
        return
    header, cells = compare_table_rows(result["rows"])
    # two tables, so each fits a terminal: the numbers that rank, then what each artefact is
    what = ("arrangement", "steps", "precision", "params", "GMACs", "MiB")
    best = result["decision"]["best"]
    for title, columns in (
        ("artefacts, best first (◆ = Pareto front: mIoU vs FPS at batch 1)", None),
        ("what each artefact is", what),
    ):
        keep = [
            i
            for i, h in enumerate(header)
            if i == 0 or (h in columns if columns else h not in (*what, "measured on"))
        ]
        table = Table(title=title, box=box.SIMPLE_HEAD)
        for i in keep:
            table.add_column(
                "◆" if header[i] == "Pareto" else header[i],
                justify="left" if i == 0 or header[i] in what else "right",
                no_wrap=header[i] not in ("steps", "worst condition"),  # never cut a number
            )
        for row, cell in zip(result["rows"], cells, strict=True):
            table.add_row(
                *(cell[i] for i in keep), style="bold green" if row["name"] == best else None
            )
        console.print(table)
    for line in result["decision"]["summary"]:
        say(line)
    for name, why in result["decision"]["lost"].items():
        say(f"  {name}: {why}")
    for note in result["notes"]:
        say(f"[yellow]note:[/yellow] {note}")
    for path in (md, html):
        if path is not None:
            say(f"wrote {path}")


@app.command()
def check(
    artifact: Annotated[Path, typer.Argument(help="ONNX artefact")],
    data: Annotated[
        Path | None, typer.Option(help="Kamino root (default: built-in sample)")
    ] = None,
    frames: Annotated[int, typer.Option(min=1, help="eval frames to compare on")] = 8,
    threshold: Annotated[
        float, typer.Option(help="minimum pixel agreement with ONNX Runtime CPU (0–1)")
    ] = 0.995,
    runtime: Annotated[
        list[str] | None,
        typer.Option(help="only these runtimes (repeatable; default: every one present)"),
    ] = None,
    iterations: Annotated[int, typer.Option(min=1, help="latency runs per runtime")] = 5,
    threads: Annotated[int, typer.Option(min=1)] = 2,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    input_format: InputFormatOption = None,
    classes: ClassesOption = None,
) -> None:
    """Same frames in every runtime present; exit 1 if one disagrees with ONNX Runtime CPU."""
    from .check import check as run_check

    result = run_check(
        artifact,
        data,
        frames,
        runtime,
        threshold,
        iterations=iterations,
        threads=threads,
        log=say,
        metadata=_metadata(artifact, input_format, classes),
    )
    if as_json:
        typer.echo(json.dumps(result))
    else:
        from rich import box

        table = Table(
            title=f"{artifact} on {len(result['frames'])} frames ({result['data']})",
            box=box.SIMPLE_HEAD,
        )
        for col in ("runtime", "agree %", "worst %", "max|Δ|", "mIoU %", "ms", "FPS", ""):
            table.add_column(col, justify="left" if col == "runtime" else "right", no_wrap=True)
        for name, r in result["runtimes"].items():
            if "error" in r:
                table.add_row(name, *["–"] * 6, "[red]FAIL[/red]")
                continue
            lat = r["latency"]
            table.add_row(
                name,
                f"{100 * r['agreement']:.3f}",
                f"{100 * r['min_frame_agreement']:.3f}",
                "–" if r["max_abs_diff"] is None else f"{r['max_abs_diff']:.2e}",
                "–" if r["miou"] is None else f"{100 * r['miou']:.2f}",
                f"{lat['mean_ms']:.2f}",
                f"{lat['fps']:.1f}",
                "[green]ok[/green]" if r["passed"] else "[red]FAIL[/red]",
            )
        console.print(table)
        for name, r in result["runtimes"].items():
            say(f"[dim]{name}: {r.get('runtime') or r.get('error')}[/dim]")
        for name, why in result["unavailable"].items():
            say(f"[dim]{name}: not checked, {why}[/dim]")
        for note in result["notes"]:
            say(f"[yellow]note:[/yellow] {note}")
    if not result["passed"]:
        for failure in result["failures"]:
            console.print(f"[red]check failed:[/red] {failure}", highlight=False, soft_wrap=True)
        raise SystemExit(1)
    if not as_json:
        say(
            f"[green]all {len(result['runtimes'])} runtime(s) agree[/green] (≥ {100 * threshold:.2f} %)"
        )


@app.command()
def bench(
    artifact: Annotated[Path, typer.Argument(help="ONNX artefact")],
    runtime: Annotated[str, typer.Option(help="onnxruntime | openvino")] = "onnxruntime",
    providers: Annotated[
        str, typer.Option(help="comma-separated ORT providers, or the OpenVINO device")
    ] = "",
    iterations: Annotated[int, typer.Option(min=1)] = 500,
    warmup: Annotated[int, typer.Option(min=0)] = 20,
    batches: Annotated[str, typer.Option(help="comma-separated batch sizes")] = "1,4",
    threads: Annotated[int, typer.Option(min=1)] = 2,
    out: Annotated[
        Path | None, typer.Option(help="JSON to write (default <stem>.bench-<host>.json)")
    ] = None,
) -> None:
    """Time an artefact on this machine (numpy + a runtime only); JSON for `compare`."""
    from .bench import bench as run_bench
    from .bench import parse_batches, summary_lines, write_bench

    result = run_bench(
        artifact,
        runtime,
        [p for p in providers.split(",") if p] or None,
        iterations,
        warmup,
        parse_batches(batches),
        threads,
    )
    path = write_bench(result, out)
    for line in summary_lines(result):
        say(line)
    say(f"[green]wrote {path}[/green]")


@app.command()
def robustness(
    artifact: Annotated[Path, typer.Argument(help="ONNX artefact")],
    reference: Annotated[Path, typer.Option(help="the PyTorch checkpoint it was made from")],
    data: Annotated[
        Path | None, typer.Option(help="Kamino root (default: built-in sample)")
    ] = None,
    frames: Annotated[int, typer.Option(min=1)] = 8,
    levels: Annotated[
        str, typer.Option(help="comma-separated severity levels in 0–1")
    ] = "0,0.25,0.5,0.75,1",
    out: Annotated[Path, typer.Option(help="folder for robustness.json/.html/.png")] = Path(
        "robustness"
    ),
    input_format: InputFormatOption = None,
    classes: ClassesOption = None,
) -> None:
    """Fog and Gaussian-noise curves: reference vs artefact mIoU at increasing severity."""
    from .robustness import robustness as run_robustness

    try:
        parsed = [float(v) for v in levels.split(",") if v.strip()]
    except ValueError:
        raise CmsnetError(f"--levels: expected numbers such as 0,0.5,1, got {levels!r}") from None
    result = run_robustness(
        artifact,
        reference,
        data,
        frames,
        parsed,
        out_dir=out,
        log=say,
        metadata=_metadata(artifact, input_format, classes),
    )
    for name, rows in result["curves"].items():
        worst = max(rows, key=lambda r: r["drop_pp"] if r["drop_pp"] is not None else -1e9)
        say(
            f"{name}: worst drop {worst['drop_pp']:.2f} pp at {worst['severity_pct']:.1f} %"
            if worst["drop_pp"] is not None
            else f"{name}: no mIoU"
        )
    say(f"[green]wrote {out}/robustness.json, robustness.html, robustness.png[/green]")


# --- comparison, checking and benchmarking commands (issue 6) end ---


@app.command()
def verify(
    folder: Annotated[Path, typer.Argument(help="an artefact folder (report.json inside)")],
) -> None:
    """Re-hash the artefact and re-check its accuracy on a few frames against its report."""
    from .verify import verify as run_verify

    result = run_verify(folder)
    say(
        f"[green]verified[/green] {folder}: sha256 ok, mIoU {100 * (result['miou_measured'] or 0):.2f} % "
        f"on {result['frames']} frames (report {100 * (result['miou_report'] or 0):.2f} %)"
    )


@app.command()
def describe(
    artifact: Annotated[Path, typer.Argument(help="ONNX artefact")],
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """What an artefact says about itself: metadata, I/O, ops, MACs, size, each conv's precision."""
    from .describe import describe as run_describe
    from .describe import describe_lines

    result = run_describe(artifact)
    if as_json:
        typer.echo(json.dumps(result))
        return
    for line in describe_lines(result):
        say(line)


@app.command()
def predict(
    artifact: Annotated[Path, typer.Argument(help="ONNX artefact")],
    inputs: Annotated[
        list[Path],
        typer.Argument(help="images, folders, a Kamino root, LabelMe files, videos"),
    ],
    out: Annotated[Path, typer.Option(help="folder for the label PNGs, overlays, videos")],
    runtime: Annotated[str, typer.Option(help="onnxruntime | openvino")] = "onnxruntime",
    overlay: Annotated[bool, typer.Option(help="also write the labels over the image")] = False,
    video: Annotated[
        bool, typer.Option(help="a video input gives one overlay video (else PNGs per frame)")
    ] = False,
    compare: Annotated[
        Path | None,
        typer.Option(help="another artefact: side-by-side overlays and the disagreement map"),
    ] = None,
    threads: Annotated[int, typer.Option(min=1)] = 2,
    input_format: InputFormatOption = None,
    classes: ClassesOption = None,
) -> None:
    """Colourised labels (the report's palette) for the team's own images and videos."""
    from .predict import predict as run_predict

    if runtime not in ("onnxruntime", "openvino"):
        raise CmsnetError(f"--runtime: expected onnxruntime or openvino, got {runtime!r}")
    result = run_predict(
        artifact,
        inputs,
        out,
        runtime,  # type: ignore[arg-type]
        overlays=overlay,
        video=video,
        compare=compare,
        threads=threads,
        metadata=_metadata(artifact, input_format, classes),
        warn=lambda line: console.print(
            f"[yellow]{line}[/yellow]", highlight=False, soft_wrap=True
        ),
    )
    say(f"[green]wrote {len(result.written)} file(s) to {out}[/green] ({result.frames} frames)")
    for name, agreement in result.agreement.items():
        say(f"{name}: the two artefacts agree on {100 * agreement:.2f} % of pixels")
    if result.failed:
        raise CmsnetError(
            f"{len(result.failed)} input(s) could not be read: " + ", ".join(result.failed), out
        )


@app.command()
def schema() -> None:
    """Print the recipe JSON Schema (for editors)."""
    from .recipe import json_schema

    typer.echo(json.dumps(json_schema(), indent=2))


def quiet_onnxruntime() -> None:
    """ONNX Runtime warns about every unused initializer quantization leaves; keep errors only."""
    import onnxruntime

    onnxruntime.set_default_logger_severity(3)


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0].endswith((".yaml", ".yml")):
        args.insert(0, "run")
    logging.basicConfig(format="warning: %(message)s", level=logging.WARNING)
    quiet_onnxruntime()
    try:
        # typer (non-standalone) turns Ctrl-C/SIGTERM into a returned 130 and `Exit(n)` into n
        code = app(args, standalone_mode=False)
    except CmsnetError as exc:
        console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        code = 130
    except click.ClickException as exc:  # usage errors: bad option, missing argument
        exc.show()
        raise SystemExit(exc.exit_code) from None
    except typer.Abort:
        raise SystemExit(1) from None
    if code == 130:
        console.print("[red]interrupted[/red]: nothing was published")
    if isinstance(code, int) and code:
        raise SystemExit(code)
