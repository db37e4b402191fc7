"""Finished artefacts scored against their recipe's reference network, on any split of any data.

    python benchmarks/agreement.py recipes/cm3_pruned_int8.yaml \
        artifacts/cm3_pruned_int8/model.int8.onnx [more.onnx ...] [--data ROOT] [--splits val,test]

A report scores its artefact on the data it was made from. This scores files already made, on
other frames (a freshly generated set of another seed, a real Kamino root): the recipe names the
reference (the PyTorch network of its checkpoint, the one its report compares with), and every file is
run as its metadata says (a TensorRT file through the engine's stand-in) and compared with that
reference frame by frame: pixel agreement, mIoU and headline mIoU drop, the worst condition, each
with its 90 % interval (paired bootstrap over sequences), and every file's agreement minus the
first file's, resampled together (does the second file agree better, or is it noise?). Nothing is
trained or calibrated, so it is as cheap as two evaluations.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cmsnet_export.log_setup import quiet_onnxruntime
from cmsnet_export.report.format import pct_interval, pp_interval
from cmsnet_export.variants import RecipeVariants, row_figures


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument(
        "recipe", type=Path, help="the recipe whose reference the files are scored against"
    )
    parser.add_argument("artefacts", type=Path, nargs="+", help="ONNX files")
    parser.add_argument(
        "--data", type=Path, default=None, help="Kamino root (default: the recipe's)"
    )
    parser.add_argument("--splits", default="val,test")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    for path in args.artefacts:
        if not path.is_file():
            parser.error(f"{path}: no such file")
    quiet_onnxruntime()
    files = {f"{p.parent.name}/{p.name}": p for p in args.artefacts}
    with RecipeVariants.opened(args.recipe, args.data, "cmsnet-agreement-") as v:
        print(
            f"\nagainst {v.recipe.model.arrangement or 'the reference'} on {v.base.data.source}\n"
        )
        print(
            "| artefact | split | frames | pixel agreement % | mIoU drop pp | headline drop pp "
            "| worst condition pp | agreement vs the first file, pp |"
        )
        print("|---|---|---|---|---|---|---|---|")
        first = next(iter(files))
        for split in args.splits.split(","):
            scored = v.score(files, split, args.threads)
            for name in files:
                f = row_figures(scored, name, v.base.class_names, first)
                versus = "–" if f.versus_baseline is None else pp_interval(*f.versus_baseline)
                print(
                    f"| {name} | {split} | {scored['reference'].frames} | "
                    f"{pct_interval(f.agreement, f.agreement_interval)} | "
                    f"{pp_interval(f.drop, f.drop_interval)} | "
                    f"{pp_interval(f.headline_drop, f.headline_interval)} | "
                    f"{f.worst_condition} {pp_interval(f.worst_drop, f.worst_interval)} | {versus} |"
                )
        print("\n(brackets: 90 % intervals, paired bootstrap over the split's sequences)")


if __name__ == "__main__":
    main()
