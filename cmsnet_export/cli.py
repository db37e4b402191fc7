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
from typing import Annotated

import typer
from rich.table import Table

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
    max_steps: Annotated[
        int | None, typer.Option(help="stop after this step (resumable)")
    ] = None,
) -> None:
    """Train an arrangement on a Kamino root's train split (CPU), resumable; writes safetensors."""
    from .train import load_train_config
    from .train import train as run_training

    cfg = load_train_config(config)
    result = run_training(cfg, max_steps=max_steps, log=say)
    if result["finished"]:
        test = result["metrics"]["test"]
        say(f"[green]wrote {cfg.output}[/green]: test mIoU {100 * (test['miou'] or 0):.1f} %")


@app.command("eval")
def eval_(
    model: Annotated[Path, typer.Argument(help="checkpoint (.safetensors) or ONNX file")],
    data: Annotated[
        Path | None, typer.Option(help="Kamino root (default: built-in sample)")
    ] = None,
    split: Annotated[str, typer.Option()] = "test",
    frames: Annotated[int | None, typer.Option(min=1, help="at most this many frames")] = None,
    input: Annotated[
        str | None, typer.Option("--input", help="HxW (ONNX: from the graph)")
    ] = None,
    strict: Annotated[bool, typer.Option(help="a corrupt frame is an error")] = False,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Every metric per class, overall and per condition, on a split of a Kamino tree."""
    from .evaluate_cli import evaluate_model

    result = evaluate_model(
        model, data, split, frames, _size(input) if input else None, strict, say
    )
    if as_json:
        typer.echo(json.dumps(result))
        return
    from .evaluate_cli import print_evaluation

    print_evaluation(result, console)


@app.command()
def schema() -> None:
    """Print the recipe JSON Schema (for editors)."""
    from .recipe import json_schema

    typer.echo(json.dumps(json_schema(), indent=2))


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0].endswith((".yaml", ".yml")):
        args.insert(0, "run")
    logging.basicConfig(format="warning: %(message)s", level=logging.WARNING)
    try:
        app(args, standalone_mode=False)
    except CmsnetError as exc:
        console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        console.print("[red]interrupted[/red]; nothing was published")
        raise SystemExit(130) from None
    except Exception as exc:  # click usage errors
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            raise SystemExit(exc.exit_code) from None
        if isinstance(exc, click.exceptions.Abort):
            raise SystemExit(1) from None
        raise
