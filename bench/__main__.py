"""`python -m bench NAME [args...]`: run one bench; with no NAME (or --help), list them."""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

from bench import BENCHES

FOLDER = Path(__file__).resolve().parent


def summary(name: str) -> str:
    """The first line of the bench's docstring, read without importing it (no numpy, no compiling)."""
    docstring = ast.get_docstring(ast.parse((FOLDER / f"{name}.py").read_text())) or ""
    return docstring.splitlines()[0] if docstring else ""


def usage() -> str:
    lines = ["usage: python -m bench NAME [args...]   (python -m bench NAME --help: its options)", "", "benches:"]
    lines += [f"  {name:16s} {summary(name)}" for name in BENCHES]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    name, args = argv[0], argv[1:]
    if name not in BENCHES:
        print(f"no bench {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    sys.argv = [f"python -m bench {name}", *args]  # argparse's usage line names the command that ran
    importlib.import_module(f"bench.{name}").main(args)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
