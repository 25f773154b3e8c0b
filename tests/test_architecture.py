"""The house's rules, checked: one installed name, a core without frameworks,
imports that run one way (docs/architecture.md)."""

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
FRAMEWORKS = ("torch", "fastapi", "uvicorn", "starlette", "sqlalchemy", "matplotlib")
# Where each installed package lives in the repository.
FOLDERS = {
    "efiln.service": ROOT / "service",
    "efiln.training": ROOT / "training",
    "efiln.clients": ROOT / "clients",
    "efiln": ROOT / "efiln",
}
# A module is one job, a function fits a screen (the brief's sizes).
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 400, 80


def modules() -> dict[str, Path]:
    """Every module of the installed package, by dotted name."""
    found = {}
    for package, folder in FOLDERS.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            name = ".".join((package, *parts)).removesuffix(".__init__")
            found[name] = path
    return found


def layer(name: str) -> str:
    for top in ("efiln.service", "efiln.training", "efiln.clients"):
        if name == top or name.startswith(top + "."):
            return top
    return "efiln.cli" if name == "efiln.cli" else "core"


def imported(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def test_the_wheel_has_one_top_level_name():
    setuptools = PYPROJECT["tool"]["setuptools"]
    assert all(p == "efiln" or p.startswith("efiln.") for p in setuptools["packages"])
    assert setuptools["package-dir"] == {
        "efiln": "efiln",
        "efiln.service": "service",
        "efiln.training": "training",
        "efiln.clients": "clients",
    }
    # every folder with code is a listed package, so none is left out of the wheel
    packages = {name for name, path in modules().items() if path.name == "__init__.py"}
    assert packages == set(setuptools["packages"])


@pytest.mark.parametrize("rule", ["core", "efiln.service", "efiln.training", "efiln.clients"])
def test_imports_run_one_way(rule):
    """The CLI is the top floor; the core imports neither half; the halves not each other; the client
    programs talk to the service over the wire and the server imports none of them."""
    forbidden = {
        "core": ("efiln.service", "efiln.training", "efiln.clients", "efiln.cli", *FRAMEWORKS),
        "efiln.service": ("efiln.training", "efiln.clients", "efiln.cli", "torch", "matplotlib"),
        "efiln.training": ("efiln.service", "efiln.clients", "efiln.cli", "fastapi", "uvicorn", "sqlalchemy"),
        "efiln.clients": ("efiln.service", "efiln.training", "efiln.cli", "torch", "fastapi", "sqlalchemy"),
    }[rule]
    bad = [
        f"{name} imports {target}"
        for name, path in modules().items()
        if layer(name) == rule
        for target in imported(path)
        if any(target == f or target.startswith(f + ".") for f in forbidden)
    ]
    assert not bad, bad


def test_the_repository_folders_are_not_importable_under_their_own_names():
    """Code imports efiln.service and efiln.training, never the bare folder names."""
    bad = [
        f"{path.relative_to(ROOT)} imports {target}"
        for path in [*ROOT.glob("*/**/*.py")]
        if ".venv" not in path.parts
        for target in imported(path)
        if target.split(".")[0] in ("service", "training")
    ]
    assert not bad, bad


def test_importing_every_core_module_loads_no_framework():
    core = sorted(name for name in modules() if layer(name) == "core")
    assert "efiln.solver" in core and "efiln.bundle" in core
    code = (
        "import importlib, sys\n"
        f"for name in {core!r}: importlib.import_module(name)\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {FRAMEWORKS!r}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", out.stdout


def test_serving_loads_no_torch():
    code = (
        "import sys\nimport efiln.service.main\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'matplotlib', 'tqdm')"
        " or m.startswith('efiln.training')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", out.stdout


def imports_where(prefix: str, wrong) -> list[str]:
    """'<module> imports <name>' for each import that wrong(module, name) names, in the modules under prefix."""
    found = {name: path for name, path in modules().items() if name.startswith(prefix)}
    assert found, f"no modules under {prefix}"
    return [f"{name} imports {t}" for name, path in found.items() for t in imported(path) if wrong(name, t)]


def test_the_store_is_a_repository():
    """The store reads and writes rows: it knows nothing of tracks, filters, routes or HTTP."""
    forbidden = (
        "efiln.service.tracks",
        "efiln.service.ingest",
        "efiln.service.routes",
        "efiln.service.pipeline",
        "efiln.tracking",
        "fastapi",
        "starlette",
    )

    def wrong(_, target):
        return any(target == f or target.startswith(f + ".") for f in forbidden)

    bad = imports_where("efiln.service.store", wrong)
    assert not bad, bad


def test_no_route_imports_another():
    """Routes are thin, one file per resource: what two share lives in deps.py (or below), not in a route."""
    routes = "efiln.service.routes."
    bad = imports_where(routes, lambda name, target: target.startswith(routes) and not target.startswith(name))
    assert not bad, bad


def test_a_module_is_one_job():
    long = {name: n for name, path in modules().items() if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_a_function_fits_a_screen():
    long = [
        f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)"
        for path in modules().values()
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        and (n := node.end_lineno - node.lineno + 1) > MAX_FUNCTION_LINES
    ]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"
