"""The sweep file: a base recipe and axes (or a list of recipe files) expanded to named variants.

Every variant is written out as an ordinary recipe and validated by the recipe loader itself
before anything runs, so a variant runs exactly as ``cmsnet-export VARIANT.yaml`` would, and its
recipe file's sha256 is what a rerun compares with the finished artefact's report to skip it.
An axis is a dotted key into the recipe: ``model.arrangement``, ``data.eval_frames``,
``steps.quantize`` (the whole step: ``null`` leaves it out, a mapping adds or replaces it) or
``steps.prune.ratio`` (a field of a step the recipe has). Its values are a list (names made from
the values) or a mapping of name → value; ``set`` gives keys the same value in every variant.
"""

from __future__ import annotations

import hashlib
import itertools
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..checkpoint import recorded_arrangement
from ..config_io import read_yaml, validate
from ..errors import CmsnetError, DataError, RecipeError
from ..models.cmsnet import arrangement
from ..recipe import Recipe, load_recipe
from ..steps import STEPS

#: the recipe keys that hold paths (relative ones are resolved against the file they are in)
PATH_KEYS = (("model", "checkpoint"), ("model", "keras_weights"), ("data", "root"))
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


class SweepFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=100)
    description: str = ""
    base: Path | dict[str, Any] | None = Field(
        None, description="a recipe file (relative to the sweep file) or an inline recipe"
    )
    set: dict[str, Any] = Field(
        default_factory=dict, description="dotted keys set in the base for every variant"
    )
    axes: dict[str, list[Any] | dict[str, Any]] = Field(default_factory=dict)
    recipes: list[Path] = Field(default_factory=list, description="recipe files run as they are")

    @model_validator(mode="after")
    def _something_to_run(self) -> SweepFile:
        if self.axes and self.base is None:
            raise ValueError("axes need a base recipe")
        if self.base is None and not self.recipes:
            raise ValueError("give a base recipe (with axes) or a list of recipes")
        return self


@dataclass
class Variant:
    """One recipe of the sweep: its file (written for axes, the user's own for ``recipes``)."""

    name: str
    labels: dict[str, str]
    text: str | None  # the YAML to write; None for a listed recipe file
    path: Path
    recipe: Recipe
    sha256: str


@dataclass
class SweepPlan:
    name: str
    path: Path
    sha256: str
    variants: list[Variant]


def _label(value: Any, key: str, index: int) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):  # as YAML writes it
        return str(value).lower()
    if isinstance(value, dict | list):
        return f"{key.rsplit('.', 1)[-1]}{index}"
    return _UNSAFE.sub("-", str(value)).strip("-") or f"v{index}"


def _axis_values(key: str, values: list[Any] | dict[str, Any]) -> list[tuple[str, Any]]:
    if isinstance(values, dict):
        pairs = [(_UNSAFE.sub("-", str(k)), v) for k, v in values.items()]
    else:
        pairs = [(_label(v, key, i), v) for i, v in enumerate(values)]
    if not pairs:
        raise RecipeError(f"axes.{key}: no values")
    if len({label for label, _ in pairs}) != len(pairs):
        raise RecipeError(f"axes.{key}: two values get the same name; name them (a mapping)")
    return pairs


def _set_step(steps: list[Any], name: str, field: list[str], value: Any) -> None:
    """``steps.<name>[.<field>…]`` on the recipe's list of one-key step mappings."""
    if name not in STEPS:
        raise RecipeError(f"unknown step {name!r}; known steps: {', '.join(STEPS)}")
    at = next((i for i, s in enumerate(steps) if isinstance(s, dict) and name in s), None)
    if field:
        if at is None:
            raise RecipeError(f"the recipe has no {name!r} step to set {'.'.join(field)} in")
        config = steps[at][name] = dict(steps[at][name] or {})
        *inner, leaf = field
        for part in inner:
            config = config.setdefault(part, {})
            if not isinstance(config, dict):
                raise RecipeError(f"{part} is not a mapping")
        config[leaf] = value
    elif value is None:
        if at is not None:
            del steps[at]
    elif at is not None:
        steps[at] = {name: value}
    else:  # torch-level steps go before the export, ONNX-level ones at the end
        level = STEPS[name].level
        export = next((i for i, s in enumerate(steps) if isinstance(s, dict) and "export" in s), 0)
        steps.insert(export if level == "torch" else len(steps), {name: value})


def apply_axis(recipe: dict[str, Any], key: str, value: Any) -> None:
    """Set one dotted key of a raw recipe mapping (in place)."""
    parts = key.split(".")
    if parts[0] == "steps":
        if len(parts) < 2:
            raise RecipeError("steps: an axis names a step (steps.quantize, steps.prune.ratio)")
        steps = recipe.setdefault("steps", [])
        if not isinstance(steps, list):
            raise RecipeError("steps: expected a list")
        recipe["steps"] = steps = [dict(s) if isinstance(s, dict) else s for s in steps]
        _set_step(steps, parts[1], parts[2:], value)
        return
    target = recipe
    for part in parts[:-1]:
        nxt = target.get(part)
        target[part] = nxt = dict(nxt) if isinstance(nxt, dict) else {}
        target = nxt
    target[parts[-1]] = value


def _resolve_paths(recipe: dict[str, Any], base: Path) -> None:
    for section, key in PATH_KEYS:
        block = recipe.get(section)
        if isinstance(block, dict) and isinstance(block.get(key), str | Path):
            path = Path(block[key]).expanduser()
            block[key] = str(path if path.is_absolute() else (base / path).resolve())


def _base(sweep: SweepFile, folder: Path) -> dict[str, Any]:
    if isinstance(sweep.base, dict):
        return dict(sweep.base)
    assert sweep.base is not None
    path = sweep.base if sweep.base.is_absolute() else folder / sweep.base
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise RecipeError("base: expected a recipe mapping", path)
    _resolve_paths(raw, path.resolve().parent)
    return raw


def _grid(
    sweep: SweepFile, folder: Path, data: Path | None
) -> list[tuple[str, dict[str, str], str]]:
    """(name, labels, YAML text) of every point of the axes' product (``data``: every
    variant's ``data.root``, whatever the base and the axes say)."""
    base = _base(sweep, folder)
    for key, value in sweep.set.items():
        try:
            apply_axis(base, key, value)
        except RecipeError as exc:
            raise RecipeError(f"set.{key}: {exc.message}") from None
    base_name = str(base.get("name") or sweep.name)
    axes = [(key, _axis_values(key, values)) for key, values in sweep.axes.items()]
    out = []
    for point in itertools.product(*(values for _, values in axes)):
        labels = {key: label for (key, _), (label, _) in zip(axes, point, strict=True)}
        name = "_".join([base_name, *labels.values()])
        recipe = yaml.safe_load(yaml.safe_dump(base))  # a deep copy of plain data
        for (key, _), (_, value) in zip(axes, point, strict=True):
            try:
                apply_axis(recipe, key, value)
            except RecipeError as exc:
                raise RecipeError(f"variant {name}: {key}: {exc.message}") from None
        recipe["name"] = name
        if data is not None:
            apply_axis(recipe, "data.root", str(data))
        _resolve_paths(recipe, folder)
        out.append((name, labels, yaml.safe_dump(recipe, sort_keys=False)))
    return out


def _listed(file: Path, data: Path) -> tuple[str, dict[str, str], str]:
    """A listed recipe file with ``data.root`` set to ``data``: written out as a generated
    variant, so its sha256 (what a rerun skips by) says which data it ran on."""
    try:
        raw = read_yaml(file)
    except RecipeError as exc:
        raise RecipeError(f"recipes: {file}: {exc.message}") from None
    if not isinstance(raw, dict):
        raise RecipeError(f"recipes: {file}: expected a recipe mapping")
    _resolve_paths(raw, file.parent)
    apply_axis(raw, "data.root", str(data))
    return str(raw.get("name") or file.stem), {}, yaml.safe_dump(raw, sort_keys=False)


def _validated(name: str, path: Path, check_path: Path | None = None) -> tuple[Recipe, str]:
    """The variant's recipe as the loader reads it, and its checkpoint's recorded arrangement
    against ``model.arrangement`` (a run would find that out only in its Ray task)."""
    try:
        recipe, sha = load_recipe(check_path or path)
    except CmsnetError as exc:
        raise RecipeError(f"variant {name}: {exc.message}") from None
    model = recipe.model
    if model.checkpoint is not None and model.arrangement is not None:
        held = recorded_arrangement(model.checkpoint)
        if held is not None and held != arrangement(model.arrangement).name:
            raise RecipeError(
                f"variant {name}: model.arrangement is {model.arrangement}, but "
                f"{model.checkpoint} holds {held}"
            )
    return recipe, sha


def sweep_folder(out: Path, name: str) -> Path:
    """Where a sweep's report, variant recipes and logs go."""
    return out / f"sweep-{name}"


def load_sweep(path: Path, out: Path, data: Path | None = None) -> SweepPlan:
    """Expand and validate every variant; nothing is written (their recipe files go in the
    sweep's folder under ``out`` only once :func:`write_recipes` is called).

    ``data`` is ``--data``: the Kamino root of every variant, as a recipe run's ``--data`` is
    (listed recipe files are then written out with it, like the axes' variants).
    """
    path = Path(path)
    raw = read_yaml(path)
    sweep = validate(raw, SweepFile, path)
    if data is not None:
        data = data.expanduser().resolve()
        if not data.is_dir():
            raise DataError("--data: Kamino root does not exist", data)
    recipes_dir = sweep_folder(out, sweep.name) / "recipes"
    folder = path.resolve().parent
    listed = [f if f.is_absolute() else (folder / f).resolve() for f in sweep.recipes]
    variants: list[Variant] = []
    try:
        generated = _grid(sweep, folder, data) if sweep.base is not None else []
        if data is not None:
            generated += [_listed(f, data) for f in listed]
            listed = []
        with tempfile.TemporaryDirectory() as tmp:
            for name, labels, text in generated:
                check = Path(tmp) / f"{name}.yaml"
                check.write_text(text)
                recipe, _ = _validated(name, check)
                variants.append(
                    Variant(
                        name,
                        labels,
                        text,
                        recipes_dir / f"{name}.yaml",
                        recipe,
                        hashlib.sha256(text.encode()).hexdigest(),
                    )
                )
        for file in listed:
            recipe, sha = _validated(file.stem, file)
            variants.append(Variant(recipe.name, {}, None, file, recipe, sha))
    except RecipeError as exc:
        raise RecipeError(exc.message, path) from None
    names = [v.name for v in variants]
    if dupes := sorted({n for n in names if names.count(n) > 1}):
        raise RecipeError(f"two variants are named {', '.join(dupes)}; rename one", path)
    return SweepPlan(sweep.name, path, hashlib.sha256(path.read_bytes()).hexdigest(), variants)


def write_recipes(plan: SweepPlan) -> None:
    """Write the generated variants' recipe files (unchanged ones are left as they are)."""
    for v in plan.variants:
        if v.text is not None and (not v.path.is_file() or v.path.read_text() != v.text):
            v.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = v.path.with_suffix(".yaml.tmp")
            tmp.write_text(v.text)
            tmp.replace(v.path)
