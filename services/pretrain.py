"""``passive-rl pretrain``: pre-train the safety critic and the recovery policy offline
(`training.pretrain.pretrain`).

The offline transitions of one experiment configuration (its constraint labels, see
:meth:`offline_data.dataset.OfflineDataset.for_config`) fill a risk replay; the safety critic
and recovery policy then take ``--updates`` steps on violation-enriched batches (the reference
uses 10,000 at batch 256). A tenth of the episodes is held out to report the critic's ROC AUC.
"""

from __future__ import annotations

import argparse
import json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pretrain", help="pre-train safety critic and recovery policy offline")
    p.add_argument("--data", required=True, help="offline dataset directory")
    p.add_argument(
        "--config",
        default="agnostic",
        help="experiment whose constraint labels to learn: agnostic, eb<B>, eb<B>-ef<F> (not "
        "the self-adaptive ad<B>, ad<B>-ef<F>: offline data cannot label them; default: "
        "agnostic)",
    )
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--updates", type=int, default=10_000, help="update steps (default: 10000)")
    p.add_argument("--batch-size", type=int, default=256, help="batch size (default: 256)")
    p.add_argument(
        "--holdout",
        type=float,
        default=0.1,
        help="share of episodes held out for the AUC (default: 0.1)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    p.add_argument(
        "--risk-state",
        default="wrench+position",
        choices=["wrench", "wrench+position"],
        help="what the safety critic sees (default: wrench+position, as train; wrench: the "
        "paper's)",
    )
    p.add_argument(
        "--violation-fraction",
        type=float,
        default=0.3,
        help="share of violations per batch (default: 0.3)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from training.pretrain import pretrain

    res = pretrain(
        args.data,
        args.config,
        args.out,
        args.updates,
        args.batch_size,
        args.holdout,
        args.seed,
        progress=not args.no_progress,
        risk_state=args.risk_state,
        violation_fraction=args.violation_fraction,
    )
    print(
        json.dumps(
            {k: round(v, 4) if isinstance(v, float) else v for k, v in res.items()}, indent=2
        )
    )
    return 0
