"""YAML → typed config, with errors that name the file, the key path and what was expected."""

from __future__ import annotations

from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import RecipeError

M = TypeVar("M", bound=BaseModel)


class StepConfig(BaseModel):
    """Base of every step's config: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid")

    @property
    def lossy(self) -> bool:
        """Whether the step changes the network's outputs (what a ``finetune`` step recovers)."""
        return False


def read_yaml(path: Path) -> object:
    if not path.is_file():
        raise RecipeError("file not found", path)
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise RecipeError(f"malformed YAML: {where}{problem}", path) from None
    except UnicodeDecodeError:
        raise RecipeError("not a text file", path) from None


def format_validation_error(exc: ValidationError) -> str:
    """One line per problem: ``key.path: message``."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        message = err["msg"]
        if err["type"] in ("extra_forbidden", "unexpected_keyword_argument"):  # models, dataclasses
            message = "unknown key"
        lines.append(f"{loc}: {message}")
    return "; ".join(lines)


def validate(data: object, model: type[M], path: Path) -> M:
    if data is None:
        raise RecipeError("file is empty", path)
    if not isinstance(data, dict):
        raise RecipeError(f"expected a mapping at the top level, found {type(data).__name__}", path)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise RecipeError(format_validation_error(exc), path) from None


def load_yaml_model(path: Path, model: type[M]) -> M:
    return validate(read_yaml(path), model, path)
