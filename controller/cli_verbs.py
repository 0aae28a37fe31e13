"""CLI verbs of the controller side: scenarios, design, simulate, reproduce, bench."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from controller.scenario import BUILTINS

    p = sub.add_parser("scenarios", help="list the built-in scenarios")

    def _list(args: argparse.Namespace) -> int:
        for name, (desc, _) in sorted(BUILTINS.items()):
            print(f"{name:24s} {desc}")
        return 0

    p.set_defaults(func=_list)
