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

``--misses`` adds where each file's misses are: the share of them within 3 px (Euclidean, pixel
centres) of a boundary between two of the reference's classes, beside the share of all pixels
that lie there, and the commonest confusions (the reference's class → the file's, in % of the
misses). Misses at boundaries are where the logits' upsampling places an edge a pixel or two
away; the rest are regions labelled otherwise.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from cmsnet_export.log_setup import quiet_onnxruntime
from cmsnet_export.report.format import pct_interval, pp_interval
from cmsnet_export.variants import RecipeVariants, row_figures

#: how near a class boundary of the reference a miss counts as at it, in pixels
NEAR = 3.0


def near_a_boundary(labels: np.ndarray) -> np.ndarray:
    """Pixels within :data:`NEAR` px of one whose 4-neighbour has another class (both sides of
    every boundary are boundary pixels)."""
    edge = np.zeros(labels.shape, dtype=bool)
    vertical, horizontal = labels[1:] != labels[:-1], labels[:, 1:] != labels[:, :-1]
    edge[1:] |= vertical
    edge[:-1] |= vertical
    edge[:, 1:] |= horizontal
    edge[:, :-1] |= horizontal
    distance = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return distance <= NEAR


def misses_row(
    reference: Sequence[np.ndarray], labels: Sequence[np.ndarray], names: Sequence[str]
) -> str:
    """One file's misses against the reference's labels, as the ``--misses`` table's cells."""
    k = len(names)
    confusion = np.zeros((k, k), dtype=np.int64)
    missed = near_missed = near = pixels = 0
    for ref, got in zip(reference, labels, strict=True):
        ref, got = ref.astype(np.int64), got.astype(np.int64)
        wrong, at_edge = ref != got, near_a_boundary(ref)
        np.add.at(confusion, (ref[wrong], got[wrong]), 1)
        missed, near_missed = missed + int(wrong.sum()), near_missed + int((wrong & at_edge).sum())
        near, pixels = near + int(at_edge.sum()), pixels + ref.size
    if not missed:
        return f"0.00 % | – ({100 * near / pixels:.1f} %) | – |"
    commonest = np.argsort(confusion, axis=None)[::-1][:3]
    pairs = ", ".join(
        f"{names[i // k]} → {names[i % k]} {100 * confusion.flat[i] / missed:.1f} %"
        for i in commonest
        if confusion.flat[i]
    )
    return (
        f"{100 * missed / pixels:.2f} % | {100 * near_missed / missed:.1f} % "
        f"({100 * near / pixels:.1f} %) | {pairs} |"
    )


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
    parser.add_argument(
        "--misses", action="store_true", help="where the misses are (boundaries, confusions)"
    )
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
        misses: list[str] = []
        for split in args.splits.split(","):
            scored = v.score(files, split, args.threads, keep=args.misses)
            reference = scored["reference"].predictions
            misses += [
                f"| {name} | {split} | "
                + misses_row(reference, scored[name].predictions, v.base.class_names)
                for name in files
                if args.misses
            ]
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
        if misses:
            print(
                f"\n| artefact | split | misses, % of pixels | within {NEAR:g} px of a reference "
                "boundary: % of misses (% of all pixels) | commonest: reference → file, % of "
                "misses |\n|---|---|---|---|---|"
            )
            print("\n".join(misses))


if __name__ == "__main__":
    main()
