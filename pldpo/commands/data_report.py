"""The dataset card of a preference dataset, and pictures of single rows, from the rows alone.

    pldpo data-report runs/data                         # runs/data/report.md + runs/data/report/*.png
    pldpo data-report runs/data --out cards/data.md     # the card elsewhere (PNGs beside it in cards/data/)
    pldpo data-report runs/data --show town01-r003-000042 [--out row.png]

The card: scene-type shares vs the requested mix, K distribution, risk of the chosen action vs
each rejected rank, the risk-gap distribution, perturbation families per scene type, risk
component shares and the label-consistency checks (``data_gen.generation.label_checks``). ``--show`` draws
one row top-down: the scene, the chosen candidate in green, each rejected one in red with its
rank, family and main risk component, and the prompt under it.
"""

from __future__ import annotations

import argparse

from data_gen.generation.label_checks import format_checks
from data_gen.generation.report import write_report
from data_gen.generation.row_view import show


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", help="dataset directory (pldpo generate / pldpo narrate output)")
    parser.add_argument("--out", default=None,
                        help="report Markdown path (default DATA/report.md); with --show the PNG path "
                             "(default DATA/report/<ID>.png)")
    parser.add_argument("--show", default=None, metavar="ID", help="draw the row with this id instead of the card")
    parser.add_argument("--no-figures", action="store_true", help="card only, no PNGs")


def run(args: argparse.Namespace) -> int:
    if args.show is not None:

        print(f"row picture: {show(args.data, args.show, args.out)}")
        return 0

    out, card = write_report(args.data, args.out, figures=not args.no_figures)
    print(format_checks(card["checks"], card["checks_rows"]))
    print(f"dataset card: {out}")
    return 0
