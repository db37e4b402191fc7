"""The results tables of the README and docs/results.md, made from the shipped recipes' reports.

Nobody types a measured number into the docs: each table sits between two marker comments,

    <!-- results:begin summary -->
    ...
    <!-- results:end -->

(``summary``: the README's one table; ``full``: docs/results.md's), and this script rewrites what
lies between them from the reports committed in ``docs/results/<recipe>.report.json``. Those are
copies of ``artifacts/<recipe>/report.json`` (git-ignored, so not in a clone) without the two
bulky fields no table reads: ``accuracy.bootstrap`` (the per-sequence confusion matrices `compare`
pairs two reports with, so `compare docs/results/*.report.json` names no ties) and the latency
runs' ``samples_ms`` (report.html's histograms); a trimmed report is about 60 KB.

    python benchmarks/results.py            # rewrite the tables from docs/results/
    python benchmarks/results.py --update   # first copy each shipped recipe's artifacts/<name>/report.json
    python benchmarks/results.py --check    # exit 1 if a table differs from its reports (the tests run this)

A report made from other settings than its recipe file's is marked † in the tables, so a changed
recipe shows until its report is refreshed. The rule (:func:`recipe_differences`): a report is
current when every value the file sets explicitly (``yaml.safe_load`` of the file as it is now)
equals the one the report's run recorded under ``report["recipe"]``, recursively: a mapping's
keys the file leaves out are not compared (so a field the schema gains later, with its default, leaves old reports current), a list
is compared item by item and in order (the steps: the same steps in the same order, each step's
options the file writes equal to the ones the run had), numbers by value, and ``true`` is not ``1``.
Comments, formatting, key order and the defaults the file leaves unwritten therefore do not count.
The paths (``model.checkpoint``, ``model.keras_weights``, ``data.root``), which the report records
resolved on the machine that ran it, count as equal when the file's, resolved against the
recipe's folder, names the same file: for the weights, by their sha256 when the file is in this
checkout and the report has ``model.checkpoint_sha256`` (retrained weights mark the report too),
otherwise by the path as written, less its leading ``..``, ending the recorded one (an absolute
path: by its file name). A recipe file that is missing or not a mapping, or a report without its
recorded recipe, marks the report. ``python benchmarks/results.py`` prints each marked report's
first differences.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import textwrap
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmsnet_export.bench import sha256
from cmsnet_export.errors import CmsnetError
from cmsnet_export.report.compare import load_inputs, make_row
from cmsnet_export.report.format import MISSING, mib, num, pct, pct_interval, pp_interval
from cmsnet_export.report.markdown import table

ROOT = Path(__file__).resolve().parent.parent
#: Where the committed reports live, relative to the project root.
REPORTS = Path("docs/results")
#: The files whose marked tables this script owns.
DOCUMENTS = (Path("README.md"), Path("docs/results.md"))
#: Fields left out of the committed copies (see the module docstring); ``*``: every key there.
DROPPED = (("accuracy", "bootstrap"), ("latency", "*", "*", "samples_ms"))
#: Linked from under each table (what the brackets are).
ACCURACY = Path("docs/accuracy.md")
#: The main job's row comes first.
MAIN = "cm3_int8"
STALE_MARK = "†"
#: A marked table: the markers on lines of their own (prose may quote them).
MARKED = re.compile(
    r"^(?P<begin><!-- results:begin (?P<kind>[a-z]+)[^>]*-->\n)(?P<body>.*?)"
    r"^(?P<end><!-- results:end -->)$",
    re.DOTALL | re.MULTILINE,
)
BEGIN = re.compile(r"^<!-- results:begin", re.MULTILINE)


@dataclass(frozen=True)
class Entry:
    """One committed report and what the table needs beyond compare's row."""

    name: str
    report: Mapping[str, Any]
    row: Mapping[str, Any]  # compare's row: precision, drops, intervals, speedup, machine
    stale: bool  # made from other settings than its recipe file's (see recipe_differences)
    why: tuple[str, ...] = ()  # the differences that make it stale


def _b1(report: Mapping[str, Any], who: str) -> Mapping[str, Any]:
    return ((report.get("latency") or {}).get(who) or {}).get("1") or {}


def _ms(x: float | None) -> str:
    return num(x, ".1f")


def _name(e: Entry) -> str:
    text = f"`{e.name}`" + (f" {STALE_MARK}" if e.stale else "")
    return f"**{text}** (main job)" if e.name == MAIN else text


def _target(e: Entry) -> str:
    return str((e.report.get("target") or {}).get("name") or MISSING)


def _drop(e: Entry) -> str:
    return pp_interval(e.row.get("miou_drop_pp"), e.row.get("miou_drop_interval"))


def _miou(e: Entry) -> str:
    return f"{pct(e.row.get('reference_miou'))} → {pct(e.row.get('miou'))}"


def _worst(e: Entry) -> str:
    if not e.row.get("worst_condition"):
        return MISSING
    drop = pp_interval(e.row["worst_drop_pp"], e.row.get("worst_drop_interval"))
    return f"{e.row['worst_condition']} {drop}"


def _agreement(e: Entry) -> str:
    acc = e.report.get("accuracy") or {}
    bounds = (acc.get("intervals") or {}).get("pixel_agreement")
    return pct_interval(acc.get("pixel_agreement"), bounds)


def _latency(e: Entry) -> str:
    """Mean ms ± std % of the artefact and of PyTorch: the std says how quiet the machine was."""
    art, ref = _b1(e.report, "artifact"), _b1(e.report, "reference")
    return " / ".join(
        f"{_ms(s.get('mean_ms'))} ± {num(s.get('std_pct'), '.0f')} %" for s in (art, ref)
    )


def _runs(e: Entry) -> str:
    return str(_b1(e.report, "artifact").get("iterations", MISSING))


def _speedup(e: Entry) -> str:
    return MISSING if e.row.get("speedup") is None else "×" + num(e.row["speedup"])


def _fps(e: Entry) -> str:
    return f"{num(e.row.get('fps_1'), '.1f')} / {num(e.row.get('fps_4'), '.1f')}"


def _machine(e: Entry) -> str:
    m = e.row.get("machine") or {}
    return f"{m.get('cpu') or MISSING} ({m.get('isa') or MISSING}, {m.get('threads')} threads)"


def _frames(e: Entry) -> str:
    data = e.report.get("data") or {}
    where = "built-in sample" if data.get("builtin_sample") else "Kamino"
    return f"{len(data.get('eval_frames') or [])} {data.get('eval_split', '?')} ({where})"


def _size(e: Entry) -> str:
    return mib(e.report.get("artifact_bytes"))


def _date(e: Entry) -> str:
    return str((e.report.get("environment") or {}).get("date", MISSING))[:10]


Column = tuple[str, Callable[[Entry], str]]
COLUMNS: dict[str, list[Column]] = {
    "summary": [
        ("recipe", _name),
        ("precision", lambda e: str(e.row.get("precision") or MISSING)),
        ("target", _target),
        ("mIoU drop", _drop),
        ("pixel agreement", _agreement),
        ("b1 ms ± std: artefact / PyTorch", _latency),
        ("speedup", _speedup),
        ("CPU (ISA)", _machine),
        ("eval frames", _frames),
        ("date", _date),
    ],
}
COLUMNS["full"] = [
    *COLUMNS["summary"][:3],
    ("mIoU % reference → artefact", _miou),
    *COLUMNS["summary"][3:4],
    ("worst condition", _worst),
    *COLUMNS["summary"][4:6],
    ("runs", _runs),
    ("FPS b1 / b4", _fps),
    *COLUMNS["summary"][6:7],
    ("MiB", _size),
    *COLUMNS["summary"][7:],
]


#: The recipe's paths: the report records them resolved (absolute, on the machine that ran it).
PATHS = (("model", "checkpoint"), ("model", "keras_weights"), ("data", "root"))
#: The paths whose file the report fingerprints: ``model.checkpoint_sha256`` is the sha256 of
#: the weights the run read (``checkpoint`` or ``keras_weights``, whichever the recipe gives).
WEIGHTS = (("model", "checkpoint"), ("model", "keras_weights"))


def recipe_differences(recipe: Path, report: Mapping[str, Any]) -> list[str]:
    """Why ``report`` is not what ``recipe`` (the file as it is now) asks for: one line per
    setting the file writes whose value the report's run did not have; empty when it is current.

    Each value the file sets explicitly is compared with ``report["recipe"]`` as the module
    docstring says, even when the file's bytes are the run's (``recipe_sha256``): equal bytes
    still name weights that may have been retrained since.
    """
    if not recipe.is_file():
        return [f"no recipe file {recipe.name}"]
    try:
        raw = yaml.safe_load(recipe.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        return [f"{recipe.name} does not parse: {type(exc).__name__}"]
    recorded = report.get("recipe")
    if not isinstance(raw, dict):
        return [f"{recipe.name} is not a mapping"]
    if not isinstance(recorded, dict):
        return ["the report records no recipe (only its sha256, which is not the file's)"]
    # as JSON holds it: tuples as lists, a YAML date as its text
    written = json.loads(json.dumps(raw, default=str))
    return _differences(written, recorded, (), _PathContext(recipe.resolve().parent, report))


@dataclass
class _PathContext:
    base: Path  # the recipe's folder, which its relative paths are resolved against
    report: Mapping[str, Any]
    hashes: dict[Path, str | None] = field(default_factory=dict)

    def weights_sha(self, path: Path) -> str | None:
        """The sha256 of the file at ``path`` in this checkout, or None if it is not here."""
        if path not in self.hashes:
            self.hashes[path] = sha256(path) if path.is_file() else None
        return self.hashes[path]


def _key(where: tuple[str | int, ...]) -> str:
    return ".".join(map(str, where)) or "(the recipe)"


def _show(value: Any) -> str:
    return json.dumps(value, ensure_ascii=False)


def _differences(
    written: Any, recorded: Any, where: tuple[str | int, ...], ctx: _PathContext
) -> list[str]:
    """``written`` (what the recipe file sets at ``where``) against ``recorded`` (the run's)."""
    if where in PATHS:
        return _path_difference(written, recorded, where, ctx)
    if len(where) == 3 and where[0] == "steps" and written is None:
        written = {}  # `- fuse_bn:` is `- fuse_bn: {}`
    if isinstance(written, dict):
        if not isinstance(recorded, dict):
            return [f"{_key(where)}: the recipe sets a mapping, the report has {_show(recorded)}"]
        out = []
        for key, value in written.items():
            if key not in recorded:
                if len(where) == 2 and where[0] == "steps":  # a step's one key: its name
                    out.append(
                        f"{_key(where)}: the recipe's step is {key!r}, the report's "
                        f"{', '.join(map(repr, recorded)) or 'none'}"
                    )
                else:
                    out.append(f"{_key((*where, key))}: set in the recipe, not in the report")
                continue
            out += _differences(value, recorded[key], (*where, key), ctx)
        return out
    if isinstance(written, list):
        if not isinstance(recorded, list):
            return [f"{_key(where)}: the recipe sets a list, the report has {_show(recorded)}"]
        if len(written) != len(recorded):
            return [
                f"{_key(where)}: {len(written)} items in the recipe, {len(recorded)} in the report"
            ]
        return [
            line
            for i, (w, r) in enumerate(zip(written, recorded, strict=True))
            for line in _differences(w, r, (*where, i), ctx)
        ]
    if _same_scalar(written, recorded):
        return []
    return [f"{_key(where)}: {_show(written)} in the recipe, {_show(recorded)} in the report"]


def _same_scalar(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return a == b
    return type(a) is type(b) and a == b


def _path_difference(
    written: Any, recorded: Any, where: tuple[str | int, ...], ctx: _PathContext
) -> list[str]:
    """The same file or folder: see the module docstring."""
    if written is None and recorded is None:
        return []
    if not isinstance(written, str) or not isinstance(recorded, str):
        return [f"{_key(where)}: {_show(written)} in the recipe, {_show(recorded)} in the report"]
    value = Path(written)
    resolved = value if value.is_absolute() else (ctx.base / value).resolve()
    sha = (ctx.report.get("model") or {}).get("checkpoint_sha256")
    if where in WEIGHTS and sha:
        here = ctx.weights_sha(resolved)
        if here is not None:
            if here == sha:
                return []
            return [
                f"{_key(where)}: {written} is not the weights the report's run read (sha256 "
                f"{here[:12]}…, the report's {str(sha)[:12]}…)"
            ]
    if str(resolved) == recorded:
        return []
    if value.is_absolute():
        tail: tuple[str, ...] = (value.name,)
    else:
        parts = Path(os.path.normpath(written)).parts
        while parts and parts[0] in ("..", "."):
            parts = parts[1:]
        tail = parts or (value.name,)
    ran = Path(recorded).parts
    if len(ran) >= len(tail) and ran[-len(tail) :] == tail:
        return []
    return [f"{_key(where)}: {written} in the recipe, the report's run read {recorded}"]


def load_entries(root: Path) -> list[Entry]:
    """The committed reports, main job first, each checked against its recipe file."""
    folder = root / REPORTS
    paths = sorted(folder.glob("*.report.json"))
    if not paths:
        raise CmsnetError(
            "no *.report.json here: run `python benchmarks/results.py --update`", folder
        )
    reports, _ = load_inputs(paths)
    entries = []
    for path, report in reports:
        name = str(report.get("name") or path.name.removesuffix(".report.json"))
        why = tuple(recipe_differences(root / "recipes" / f"{name}.yaml", report))
        entries.append(Entry(name, report, make_row(path, report), bool(why), why))
    entries.sort(key=lambda e: (e.name != MAIN, e.name))
    return entries


def render(kind: str, entries: Sequence[Entry], where: Path) -> str:
    """The Markdown between one pair of markers: the table, then what it was made from."""
    if kind not in COLUMNS:
        raise CmsnetError(f"unknown results table {kind!r}; known: {', '.join(COLUMNS)}", where)
    columns = COLUMNS[kind]
    accuracy_link = os.path.relpath(ACCURACY, where.parent)
    rows = [[cell(e) for _, cell in columns] for e in entries]
    levels = {
        float(e.row["interval_confidence"])
        for e in entries
        if e.row.get("interval_confidence") is not None
    }
    level = f"{100 * levels.pop():g} % " if len(levels) == 1 else ""
    notes = [
        f"Made by `python benchmarks/results.py` from `{REPORTS}/*.report.json` (do not edit by "
        f"hand). Brackets: each report's {level}interval (paired bootstrap over sequences, "
        f"[accuracy.md]({accuracy_link})); latency and speedup at batch 1, the artefact and "
        "PyTorch eager FP32 timed interleaved in the same run: compare speedups, not milliseconds "
        "across rows or machines.",
    ]
    if any(e.stale for e in entries):
        notes.append(
            f"{STALE_MARK} made from other settings than its recipe file's: a value the file sets "
            "(its weights' sha256 included) is not the one the report's run recorded; comments, "
            "formatting and the defaults it leaves unwritten do not count. Re-run the recipe and "
            "`python benchmarks/results.py --update`."
        )
    wrapped = [textwrap.fill(n, width=100, break_on_hyphens=False) for n in notes]
    return "\n\n".join([table([header for header, _ in columns], rows), *wrapped]) + "\n"


def regenerate(root: Path, entries: Sequence[Entry]) -> dict[Path, str]:
    """Each document's text with its marked tables rewritten."""
    out = {}
    for rel in DOCUMENTS:
        path = root / rel
        text = path.read_text(encoding="utf-8")
        found = len(MARKED.findall(text))
        if found == 0 or len(BEGIN.findall(text)) != found:
            raise CmsnetError(
                "expected results tables between '<!-- results:begin KIND -->' and "
                "'<!-- results:end -->'",
                path,
            )

        def table(m: re.Match[str], rel: Path = rel) -> str:
            return str(m["begin"] + render(m["kind"], entries, rel) + m["end"])

        out[path] = MARKED.sub(table, text)
    return out


def trimmed(report: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``report`` without :data:`DROPPED`'s fields."""
    copy = json.loads(json.dumps(report))
    for path in DROPPED:
        _remove_path(copy, path)
    return copy


def _remove_path(node: Any, path: Sequence[str]) -> None:
    if not isinstance(node, dict):
        return
    head, *rest = path
    if not rest:
        node.pop(head, None)
        return
    for key in list(node) if head == "*" else [head]:
        _remove_path(node.get(key), rest)


def update(root: Path, artifacts: Path) -> list[str]:
    """Copy each shipped recipe's report from ``artifacts`` into :data:`REPORTS`; returns what
    was copied and what had no report."""
    said = []
    (root / REPORTS).mkdir(parents=True, exist_ok=True)
    for recipe in sorted((root / "recipes").glob("*.yaml")):
        name = (yaml.safe_load(recipe.read_text(encoding="utf-8")) or {}).get("name", recipe.stem)
        source = artifacts / name / "report.json"
        if not source.is_file():
            said.append(f"{name}: no {source}, kept what {REPORTS} has")
            continue
        ((_, report),), _ = load_inputs([source])
        target = root / REPORTS / f"{name}.report.json"
        target.write_text(json.dumps(trimmed(report), indent=2) + "\n", encoding="utf-8")
        said.append(f"{name}: {source} → {target.relative_to(root)}")
    return said


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="exit 1 if a table differs")
    mode.add_argument("--update", action="store_true", help="copy fresh reports from --artifacts")
    parser.add_argument("--artifacts", type=Path, default=None, help="default: ROOT/artifacts")
    parser.add_argument("--root", type=Path, default=ROOT, help="the project (default: this one)")
    args = parser.parse_args(argv)
    root = args.root.resolve()
    try:
        if args.update:
            for line in update(root, args.artifacts or root / "artifacts"):
                print(line)
        entries = load_entries(root)
        texts = regenerate(root, entries)
    except CmsnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    differ = [p for p, t in texts.items() if p.read_text(encoding="utf-8") != t]
    if args.check:
        for p in differ:
            print(
                f"{p.relative_to(root)}: results table differs from {REPORTS}/*.report.json; "
                "run `python benchmarks/results.py`",
                file=sys.stderr,
            )
        return 1 if differ else 0
    for e in entries:
        if e.stale:
            more = f" (and {len(e.why) - 3} more)" if len(e.why) > 3 else ""
            print(f"{e.name} {STALE_MARK}: " + "; ".join(e.why[:3]) + more)
    for p in differ:
        p.write_text(texts[p], encoding="utf-8")
        print(f"wrote {p.relative_to(root)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
