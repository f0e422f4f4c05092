"""``python -m nircompile.cli.options_table``: every option of ``nircompile`` as a markdown
table (option, default, targets that take it, what it does), generated from the parser and
the target declarations, for the README."""

from __future__ import annotations

import argparse
import sys

from ..targets import TARGETS, accepting, target_options
from .app import build_parser


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown() -> str:
    """The table; the options every target takes say ``all``."""
    parser = build_parser()
    declared = {o.name: o for o in target_options()}
    rows = ["| option | default | targets | what it does |", "|---|---|---|---|"]
    for act in parser._actions:
        if isinstance(act, argparse._HelpAction) or not act.option_strings:
            continue
        flag = ", ".join(f"`{s}`" for s in act.option_strings)
        o = declared.get(act.dest)
        targets = ("all" if o is None or accepting(o) == set(TARGETS)
                   else ", ".join(n for n in TARGETS if n in accepting(o)))
        default = act.default if act.default not in (None, False) else ""
        text = o.help if o is not None else (act.help or "")
        if act.choices and act.dest != "target":
            text += f" (one of {', '.join(map(str, act.choices))})"
        if act.dest == "target":
            text = "; ".join(f"`{t.name}`: {t.summary}" for t in TARGETS.values())
        rows.append(f"| {flag} | {_cell(default) and f'`{_cell(default)}`'} | "
                    f"{targets} | {_cell(text)} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    sys.stdout.write(markdown())
