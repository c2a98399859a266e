"""Console scripts of the runtime: ``ksapr-eval`` (and ``ksapr-run``)."""
from __future__ import annotations

import argparse
import sys

from ksapr.cli_util import accuracy_table, cli_entry, dumps
from ksapr.errors import KsaprError
from ksapr.posefile import read_poses
from ksapr.runtime.evaluate import evaluate


def _eval_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ksapr-eval",
        description="Score APR predictions as the KS-APR paper does; with --train/--dth also the "
        "frames kept by pose-based retrieval (paper Algorithm 1).",
    )
    p.add_argument("--pred", help="predictions: 'image_name x y z qw qx qy qz' per line")
    p.add_argument("--gt", help="ground truth of the same frames, same format")
    p.add_argument("--train", help="database (training) poses for the retrieval filter")
    p.add_argument("--dth", type=float, help="retrieval distance threshold d_th (scene units)")
    p.add_argument("--sign-invariant", action="store_true",
                   help="quaternion distance min(|q-q'|,|q+q'|) (deviation from the paper)")
    p.add_argument("--allow-missing", action="store_true",
                   help="score the frames present in both files and report the missing counts")
    p.add_argument("--example", action="store_true",
                   help="run on the built-in synthetic example (no files needed)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


@cli_entry
def eval_main(argv=None) -> int:
    args = _eval_parser().parse_args(argv)
    if args.example:
        from ksapr.runtime.example import make_example

        train, gt, pred = make_example()
        dth = 0.3 if args.dth is None else args.dth
    else:
        if not args.pred or not args.gt:
            raise KsaprError("--pred and --gt are required (or --example)")
        if (args.train is None) != (args.dth is None):
            raise KsaprError("--train and --dth go together")
        pred, gt = read_poses(args.pred), read_poses(args.gt)
        train = read_poses(args.train) if args.train else None
        dth = args.dth
    if dth is not None and not dth > 0:
        raise KsaprError(f"--dth must be positive, got {dth}")
    ev = evaluate(pred, gt, train, dth, args.allow_missing,
                  "sign_invariant" if args.sign_invariant else "euclidean")
    d = ev.to_dict()
    if args.json:
        print(dumps(d))
        return 0
    rows = [("all frames", d["all"])]
    if d["kept"] is not None:
        rows.append(("kept (stage 1)", d["kept"]))
    print(accuracy_table(rows))
    if d["keyframe_ratio"] is not None:
        print(f"keyframe ratio (stage 1, d_th {dth:g}): {d['keyframe_ratio']:.3f}")
    if ev.missing_in_gt or ev.missing_in_pred:
        print(f"not scored: {ev.missing_in_gt} predicted frame(s) without ground truth, "
              f"{ev.missing_in_pred} ground-truth frame(s) without prediction", file=sys.stderr)
    return 0
