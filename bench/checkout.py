"""The one way a bench runs another checkout's code: `--checkout DIR`.

In this repository `efiln.service`, `efiln.training` and `efiln.clients` live
in service/, training/ and clients/, and the editable install maps them there:
PYTHONPATH=<checkout> alone would give the checkout's core under the installed
service. So a checkout runs from an overlay folder, first on PYTHONPATH and the
working directory of the process: `efiln/` holds a link to each entry of the
checkout's efiln/, and `efiln/service` (training, clients) links to the
checkout's service/ (training/, clients/); `bench` links to this working
tree's bench/, so the measuring code is the same on both sides of an A/B. The
overlay stays between runs (under the temporary folder, one per checkout), so
numba's cache beside the sources outlives a run.

A child process confirms, before it measures, that `efiln`, `efiln.service`
and `efiln.training` resolve inside the checkout.

    python -m bench.checkout MODULE:FUNCTION JSON_KWARGS   # what `call` runs in the child
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parents[1]  # the working tree this bench/ belongs to
SUBPACKAGES = ("service", "training", "clients")  # efiln.<name> <- <checkout>/<name>/, where it exists
MARKERS = ("efiln/__init__.py", "service/__init__.py", "training/__init__.py", "pyproject.toml")
CHECKOUT_ENV = "EFILN_BENCH_CHECKOUT"  # set in a child: the checkout its code must come from


class NotACheckout(ValueError):
    """A folder without this project's packages: measuring it would quietly measure the installed code."""


class Checkout:
    """A folder holding a checkout of this project (a git worktree, a clone, this working tree)."""

    def __init__(self, folder: Path | str):
        root = Path(folder).expanduser().resolve()
        missing = [marker for marker in MARKERS if not (root / marker).is_file()]
        if missing or 'name = "efiln"' not in (root / "pyproject.toml").read_text():
            raise NotACheckout(f"{root} is not a checkout of this project (no {', '.join(missing) or 'efiln project'})")
        self.root = root
        self.name = root.name
        digest = hashlib.sha1(str(root).encode()).hexdigest()[:8]
        self.overlay = Path(tempfile.gettempdir()) / f"efiln-bench-{os.getuid()}" / f"{root.name}-{digest}"
        self._confirmed = False

    def __repr__(self) -> str:
        return f"Checkout({str(self.root)!r})"

    def prepare(self) -> Path:
        """The overlay folder, its links made to match the checkout as it is now."""
        package = self.overlay / "efiln"
        package.mkdir(parents=True, exist_ok=True)
        wanted = {entry.name: entry for entry in (self.root / "efiln").iterdir() if entry.name != "__pycache__"}
        wanted.update((name, self.root / name) for name in SUBPACKAGES if (self.root / name).is_dir())
        for link in package.iterdir():
            if link.is_symlink() and link.name not in wanted:
                link.unlink()
        for name, target in wanted.items():
            _link(package / name, target)
        for name in SUBPACKAGES:  # a checkout from before they were installed as efiln.* imports them top-level
            if (self.root / name).is_dir():
                _link(self.overlay / name, self.root / name)
        _link(self.overlay / "bench", HERE / "bench")
        return self.overlay

    def env(self, extra: dict[str, str] | None = None) -> dict[str, str]:
        """The environment of a process running this checkout's code (EFILN_MODELS_DIR: its models/)."""
        return {
            **os.environ,
            "EFILN_MODELS_DIR": str(self.root / "models"),
            **(extra or {}),
            "PYTHONPATH": str(self.prepare()),
            CHECKOUT_ENV: str(self.root),
        }

    def confirm(self) -> None:
        """Refuse to go on unless a process started as `env` says imports this checkout's packages."""
        if self._confirmed:
            return
        check = [sys.executable, "-c", "from bench.checkout import confirm; confirm()"]
        subprocess.run(check, env=self.env(), cwd=self.overlay, check=True)
        self._confirmed = True

    def run(self, command: list[str], env: dict[str, str] | None = None, **popen: Any) -> subprocess.Popen:
        """`command` (a Python process: sys.executable ...) started with this checkout's code."""
        self.confirm()
        return subprocess.Popen(command, env=self.env(env), cwd=self.overlay, **popen)


def _link(path: Path, target: Path) -> None:
    """`path` -> `target`, replaced atomically where it points elsewhere (two benches may share an overlay)."""
    if path.is_symlink() and Path(os.readlink(path)) == target:
        return
    spare = path.with_name(f".{path.name}.{os.getpid()}")
    spare.unlink(missing_ok=True)
    spare.symlink_to(target)
    os.replace(spare, path)


def parse(text: str) -> Checkout:
    """argparse's type for --checkout: a refusal is a usage error, with its reason."""
    try:
        return Checkout(text)
    except NotACheckout as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_option(parser: argparse.ArgumentParser, what: str) -> None:
    """The shared option: --checkout DIR, repeatable; `what` says what runs in that checkout's code."""
    parser.add_argument(
        "--checkout",
        type=parse,
        action="append",
        metavar="DIR",
        help=f"run {what} in that checkout's code (repeat it to compare checkouts; '.' is this working tree)",
    )


def confirm() -> None:
    """In a child: the packages this process imports are those of the checkout it was started for."""
    root = Path(os.environ[CHECKOUT_ENV])
    for name in ("efiln", "efiln.service", "efiln.training"):
        spec = importlib.util.find_spec(name)
        origin = Path(spec.origin).resolve() if spec and spec.origin else None
        if origin is None or not origin.is_relative_to(root):
            raise SystemExit(f"{name} resolves to {origin}, not inside the checkout {root}")


def call(checkout: Checkout, function: str, **kwargs: Any) -> Any:
    """`function` ("bench.module:name") called with `kwargs` in a process running `checkout`'s code;
    what it returns, through JSON. The child's stderr is this process's."""
    child = checkout.run(
        [sys.executable, "-m", "bench.checkout", function, json.dumps(kwargs)], stdout=subprocess.PIPE, text=True
    )
    out, _ = child.communicate()
    if child.returncode:
        raise SystemExit(f"{function} failed in {checkout.root} (exit {child.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def _child(function: str, kwargs: str) -> None:
    confirm()
    module, name = function.split(":")
    result = getattr(importlib.import_module(module), name)(**json.loads(kwargs))
    print(json.dumps(result))


if __name__ == "__main__":
    _child(*sys.argv[1:])
