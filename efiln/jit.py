"""numba's compiled loops, cached on disk so that a process starts in seconds, not after compiling them.

Every compiled loop of the core is decorated with `njit` (or `physics.compiled`, which is `njit()`). numba
keys a cached function by its own file's path, size and mtime only: a loop in kernels/ that calls or inlines
an edited function of physics.py would load its stale machine code. So the cache folder is named by a hash
of every core source file (and numba's and Python's versions): any edit to the core starts a new folder.

Where (the first that applies):
- `EFILN_JIT_CACHE=0`: no cache, every process compiles (as numba does by default);
- `EFILN_JIT_CACHE_DIR`, or else `$XDG_CACHE_HOME/efiln/numba` (default `~/.cache/efiln/numba`), with the
  hash as a subfolder;
- a folder that cannot be written (a read-only image whose cache was warmed at build, `efiln warm`) is
  copied once to a fresh temporary folder, which is used instead: numba needs to write where it reads;
- no folder can be had at all: no cache.
The folder in use is `CACHE_DIR` (None: no cache). docs/configuration.md.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numba

CORE = Path(__file__).resolve().parent
VARIABLES = ("EFILN_JIT_CACHE", "EFILN_JIT_CACHE_DIR")  # read here, at import: not the service's settings
FRONTENDS = {"service", "training", "clients"}  # installed inside efiln/, not compiled: not part of the key


def source_key() -> str:
    """A hash of the core's sources and of the versions that compile them."""
    digest = hashlib.sha256(f"{numba.__version__} {sys.version}".encode())
    for path in sorted(CORE.rglob("*.py")):
        relative = path.relative_to(CORE)
        if relative.parts[0] not in FRONTENDS:
            digest.update(str(relative).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
        return True
    except OSError:
        return False


def cache_dir() -> Path | None:
    """The folder the compiled loops are cached in, made ready; None for no cache (see the module)."""
    if os.environ.get("EFILN_JIT_CACHE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    root = os.environ.get("EFILN_JIT_CACHE_DIR") or Path(
        os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache", "efiln", "numba"
    )
    folder = Path(root) / source_key()
    if _writable(folder):
        return folder
    if not folder.is_dir():
        return None
    try:  # read-only and warmed: a writable copy
        copy = Path(tempfile.mkdtemp(prefix="efiln-numba-"))
        shutil.copytree(folder, copy, dirs_exist_ok=True)
        return copy
    except OSError:
        return None


CACHE_DIR = cache_dir()
if CACHE_DIR is not None:
    numba.config.CACHE_DIR = str(CACHE_DIR)  # type: ignore[attr-defined]  # read when each function is decorated, below and in the core


def njit(**options):
    """numba.njit as the core compiles: no GIL held, numpy's error model (1/0 is inf, not an exception),
    cached on disk where CACHE_DIR is set."""
    return numba.njit(nogil=True, error_model="numpy", cache=CACHE_DIR is not None, **options)


# A compiled helper inlined where it is called (numba's own inlining, before typing): left to LLVM it stays a
# call, which a loop's innermost step pays for. Not cached by itself: it is compiled into its callers.
inlined = numba.njit(nogil=True, error_model="numpy", inline="always")
