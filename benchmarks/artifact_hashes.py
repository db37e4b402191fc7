"""Every shipped recipe, shrunk, run end to end: the sha256 of what each one emits.

A restructure of the code must change no artefact. Running every shipped recipe at full size twice
takes hours on this machine; this runs each one with all its steps at a small input (the shipped
checkpoint's weights at ``--size``, the network is fully convolutional), on a small generated
Kamino set, with its frame counts, epochs and timing cut down, and hashes every file the run
emits except the reports (which hold timings and dates). Run it before and after a change:

    python benchmarks/artifact_hashes.py --json /tmp/before.json
    ... change the code ...
    python benchmarks/artifact_hashes.py --against /tmp/before.json     # exit 1 on a difference

The shrinking is one rule for every recipe, so the same recipe file gives the same small run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import yaml

from cmsnet_export.checkpoint import load_checkpoint, save_checkpoint
from cmsnet_export.data.synth import generate
from cmsnet_export.errors import CmsnetError
from cmsnet_export.models import ArrangementConfig, build
from cmsnet_export.pipeline import run_recipe

REPO = Path(__file__).resolve().parent.parent
CAPS: dict[str, float] = {
    "frames": 4,
    "count": 4,
    "generated": 4,
    "recalibrate_bn": 4,
    "epochs": 1,
    "batch": 2,
}
# an accuracy budget loosened so that a network at 96×160 on 13 val frames can meet it after a
# few rounds: the budget's artefact is then written, and compared, too
CAPS |= {"min_pixel_agreement": 0.9, "max_excluded": 12}
FLOORS = {"max_miou_drop": 2.0, "max_condition_drop": 10.0}
TINY_LATENCY = {"iterations": 3, "warmup": 1, "batches": [1], "threads": 1, "stop": None}
REPORTS = {"report.json", "report.md", "report.html"}


def shrink(node: Any) -> Any:
    """The recipe with every count capped (:data:`CAPS`, :data:`FLOORS`); the rest as written."""
    if isinstance(node, dict):
        return {k: _shrunk(k, v) for k, v in node.items()}
    if isinstance(node, list):
        return [shrink(v) for v in node]
    return node


def _shrunk(key: str, value: Any) -> Any:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
        if key in CAPS:
            return min(value, CAPS[key])
        if key in FLOORS:
            return max(value, FLOORS[key])
    return shrink(value)


def small_checkpoint(path: Path, size: tuple[int, int], folder: Path) -> Path:
    """The shipped weights in their own graph at ``size``, made once into ``folder``: the runs
    before and after a change then read the very same file."""
    out = folder / f"{path.stem}-{size[0]}x{size[1]}.safetensors"
    if not out.exists():
        shipped = load_checkpoint(path)
        config = ArrangementConfig.model_validate(
            {**shipped.config.model_dump(), "input_size": size}
        )
        model = build(config)
        model.load_state_dict(shipped.model.state_dict())
        save_checkpoint(model, out, shipped.class_names)
    return out


def small_recipe(
    recipe: Path, data: Path, size: tuple[int, int], checkpoints: Path, folder: Path
) -> Path:
    spec = shrink(yaml.safe_load(recipe.read_text()))
    checkpoint = (recipe.parent / spec["model"]["checkpoint"]).resolve()
    # the same recipe file (its sha256 is in the artefact's metadata) in any temporary folder
    spec["model"]["checkpoint"] = str(small_checkpoint(checkpoint, size, checkpoints))
    spec["data"] = {**spec.get("data", {}), "root": data.name}
    spec["report"] = {**spec.get("report", {}), "latency": TINY_LATENCY, "examples": 1}
    out = folder / recipe.name
    out.write_text(yaml.safe_dump(spec, sort_keys=False))
    return out


def hashes(folder: Path) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name not in REPORTS and p.suffix not in {".png", ".log"}
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("recipes", nargs="*", type=Path)
    parser.add_argument("--size", default="96x160", help="input HxW of the small runs")
    parser.add_argument("--frames", type=int, default=60, help="generated frames (seed 3)")
    parser.add_argument(
        "--checkpoints",
        type=Path,
        default=Path.home() / ".cache" / "cmsnet-export" / "artifact-hashes",
        help="where the small checkpoints are made once and kept",
    )
    parser.add_argument("--json", type=Path, help="write the hashes here")
    parser.add_argument("--against", type=Path, help="compare with an earlier --json")
    args = parser.parse_args()
    recipes = args.recipes or sorted((REPO / "recipes").glob("*.yaml"))
    size = tuple(int(v) for v in args.size.split("x"))
    args.checkpoints.mkdir(parents=True, exist_ok=True)
    found: dict[str, dict[str, str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        data = base / "kamino"
        generate(data, frames=args.frames, seed=3, size=(size[0] * 2, size[1] * 2), progress=False)
        for recipe in recipes:
            small = small_recipe(recipe, data, size, args.checkpoints, base)  # type: ignore[arg-type]
            try:
                run_recipe(small, out_dir=base / "out", log=lambda _: None)
            except (
                CmsnetError
            ) as exc:  # shrunk, a budget may not hold: the same error is the same run
                found[recipe.stem] = {"error": exc.message}
            else:
                found[recipe.stem] = hashes(
                    base / "out" / yaml.safe_load(small.read_text())["name"]
                )
            print(
                f"{recipe.stem}: "
                + ", ".join(f"{k} {v[:12]}" for k, v in found[recipe.stem].items())
            )
    if args.json:
        args.json.write_text(json.dumps(found, indent=2))
    if not args.against:
        return 0
    before = json.loads(args.against.read_text())
    differ = [n for n in found if before.get(n) != found[n]]
    for name in differ:
        print(f"DIFFERENT: {name}: {before.get(name)} → {found[name]}")
    print(f"{len(found) - len(differ)} of {len(found)} recipes byte-identical to {args.against}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
