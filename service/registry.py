"""The bundles the service answers with: every verified version of every name.

A request picks one with "model": "name" (that name's default version) or
"name@version"; no "model" means the default name's default version. The
default version of a name is the one pinned in `models/<name>/DEFAULT` (one
line: the version number), or else its newest.

A registry is never changed in place while it serves: a reload builds a new
one and the app swaps it in with one assignment, so a request that already
holds the old registry finishes on it. Bundles that did not change keep
their loaded objects (and their warm caches).
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from efiln import physics, tracking
from efiln.attitude import Attitude
from efiln.bundle import Bundle, BundleError, find_bundles, is_version, load_bundle
from efiln.network import SMALL_ROWS
from efiln.solver import DEFAULT_VALID_MAX_STD, Localizer

log = logging.getLogger("efiln.registry")

PIN_FILE = "DEFAULT"
# What `Registry.warm` compiles: the solver's paths and the tracking filter (apart, for efiln.service.warm).
WARM_PARTS = ("solver", "tracking")


class UnknownModel(LookupError):
    """No bundle answers to that name or version (404)."""


class PinFailed(RuntimeError):
    """The pin file could not be written (read-only models folder?); nothing changed (409)."""


class ReloadRefused(RuntimeError):
    """A reload that would leave the default model unservable; nothing changed (409)."""


@dataclass
class Served:
    bundle: Bundle
    localizer: Localizer

    @property
    def name(self) -> str:
        return self.bundle.name

    @property
    def version(self) -> int:
        return self.bundle.version

    @cached_property  # read by every request (a small request's metrics label, its fixes)
    def model(self) -> str:
        """name@version: what a fix, a metric and a selector call this bundle."""
        return f"{self.name}@{self.version}"


@dataclass
class Registry:
    default_name: str
    models_dir: Path | None = None
    models: dict[str, dict[int, Served]] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)  # bundle path -> why
    pins: dict[str, int] = field(default_factory=dict)  # name -> pinned default version
    valid_max_std: float = DEFAULT_VALID_MAX_STD  # the validity rule's std bound, for every Localizer

    @classmethod
    def scan(
        cls,
        models_dir: Path,
        default_name: str,
        previous: Registry | None = None,
        valid_max_std: float = DEFAULT_VALID_MAX_STD,
    ) -> Registry:
        """Load and verify every bundle under `models_dir`; log and skip bad ones.

        With `previous`, a bundle whose manifest (and so its weights' hash) is
        unchanged keeps its loaded object; a bundle that was served but is now
        bad on disk keeps being served from memory, where it was verified, and
        is reported as refused.
        """
        registry = cls(default_name, Path(models_dir), valid_max_std=valid_max_std)
        for path in find_bundles(models_dir):
            try:
                bundle = load_bundle(path)
            except BundleError as exc:
                registry.refused[str(path)] = str(exc)
                if not previous or previous.refused.get(str(path)) != str(exc):  # say it once, not every reload
                    log.error("refused bundle %s: %s", path, exc)
                kept = previous.served_from(path) if previous else None
                if kept:
                    registry.models.setdefault(kept.name, {})[kept.version] = kept
                continue
            old = previous.served_from(path) if previous else None
            if old and old.bundle.manifest == bundle.manifest:
                served = old
            else:
                served = Served(bundle, Localizer.from_bundle(bundle, valid_max_std=valid_max_std))
                log.info("loaded bundle %s@%s from %s", bundle.name, bundle.version, path)
            registry.models.setdefault(bundle.name, {})[bundle.version] = served
        registry.pins = registry._read_pins()
        return registry

    def served_from(self, path: Path) -> Served | None:
        for versions in self.models.values():
            for served in versions.values():
                if Path(served.bundle.path).resolve() == Path(path).resolve():
                    return served
        return None

    def _read_pins(self) -> dict[str, int]:
        pins: dict[str, int] = {}
        if self.models_dir is None:  # a registry built in memory has no pin files
            return pins
        for name, versions in self.models.items():
            pin_path = self.models_dir / name / PIN_FILE
            if not pin_path.is_file():
                continue
            text = pin_path.read_text().strip()
            if is_version(text) and int(text) in versions:
                pins[name] = int(text)
            else:
                self.refused[str(pin_path)] = f"pins version {text!r}, which is not served; the newest is the default"
                log.error("ignored pin %s: version %r is not served", pin_path, text)
        return pins

    def pinned(self, name: str, version: int) -> Registry:
        """Write `version` into models/<name>/DEFAULT; a registry with it as the default."""
        if version not in self.models.get(name, {}):
            raise UnknownModel(
                f"model {name!r} has no version {version}; known: {sorted(self.models.get(name, {}), reverse=True)}"
            )
        folder = Path(self.models[name][version].bundle.path).parent
        try:
            with tempfile.NamedTemporaryFile("w", dir=folder, delete=False, prefix=".pin-") as tmp:
                tmp.write(f"{version}\n")
            os.replace(tmp.name, folder / PIN_FILE)  # atomic: a reader sees the old pin or the new
        except OSError as exc:
            if "tmp" in locals():
                Path(tmp.name).unlink(missing_ok=True)
            raise PinFailed(f"cannot write {folder / PIN_FILE}: {exc.strerror or exc}") from None
        refused = {path: why for path, why in self.refused.items() if path != str(folder / PIN_FILE)}
        return replace(self, pins={**self.pins, name: version}, refused=refused)

    def default_version(self, name: str) -> int:
        return self.pins.get(name, max(self.models[name]))

    def resolve(self, selector: str | None) -> Served:
        """'name', 'name@version' or None (the default) -> the served bundle."""
        name, _, version = (selector or self.default_name).partition("@")
        versions = self.models.get(name)
        if not versions:
            raise UnknownModel(f"no model named {name!r}; known: {sorted(self.models)}")
        if not version:
            return versions[self.default_version(name)]
        if not is_version(version) or int(version) not in versions:
            raise UnknownModel(f"model {name!r} has no version {version!r}; known: {sorted(versions, reverse=True)}")
        return versions[int(version)]

    @property
    def ready(self) -> bool:
        return self.default_name in self.models

    def warm(self, parts: tuple[str, ...] = WARM_PARTS) -> None:
        """Run the default bundle down every path of the solver ("solver") and the tracking filter
        ("tracking"), so no request pays a start-up cost: their loops are compiled on first use."""
        served = self.resolve(None)
        if "tracking" in parts:
            tracking.warm(served.bundle.layout)  # the tracking filter's step
        if "solver" not in parts:
            return
        lo, hi = np.asarray(served.bundle.domain.min), np.asarray(served.bundle.domain.max)
        # The centre alone (a batch of one lays some arrays out otherwise), and
        # with a point far outside, whose root is retried from more starts.
        fields = physics.field(served.bundle.layout, np.stack([(lo + hi) / 2, hi + (hi - lo)]))
        for batch in (fields[:1], fields):
            served.localizer.localize(batch, refine=True, noise=0.05)
            served.localizer.localize(batch, refine=False)
            # depth aiding and a noise floor take loops of their own
            z = np.full(len(batch), (lo[2] + hi[2]) / 2)
            served.localizer.localize(batch, refine=True, noise=0.05, noise_floor=1e-9, z=z)
            # a body-frame reading's posterior has its own compiled loop (with and without a depth)
            level = Attitude.from_degrees(np.zeros((len(batch), 3)), (0.5, 0.5, 2.0))
            served.localizer.localize(batch, refine=True, noise=0.05, attitude=level)
            served.localizer.localize(batch, refine=True, noise=0.05, z=z, attitude=level)
        # past network.SMALL_ROWS rows the networks run mlp() and its activations' loops, not the stacked one
        wide = np.resize(fields, (SMALL_ROWS + 1, 3))
        served.localizer.localize(wide, refine=True, noise=0.05)
        served.localizer.localize(wide, refine=False)

    def served(self) -> list[Served]:
        """Every served version of every name."""
        return [served for versions in self.models.values() for served in versions.values()]

    def labels(self) -> set[str]:
        return {f"{name}@{v}" for name, versions in self.models.items() for v in versions}


def reload(current: Registry) -> tuple[Registry, dict]:
    """Rescan the models directory; the new registry and what changed.

    Raises ReloadRefused, changing nothing, when the default model would have
    no version left to serve.
    """
    if current.models_dir is None:
        raise ReloadRefused("this registry was not loaded from a models directory: nothing to rescan")
    fresh = Registry.scan(current.models_dir, current.default_name, current, current.valid_max_std)
    if current.ready and not fresh.ready:
        raise ReloadRefused(
            f"reload refused: no servable version of the default model {current.default_name!r} would remain"
        )
    if fresh.ready:
        fresh.warm()
    before, after = current.labels(), fresh.labels()
    report = {
        "loaded": sorted(after - before),
        "removed": sorted(before - after),
        "unchanged": sorted(before & after),
        "refused": fresh.refused,
        "defaults": {name: str(fresh.default_version(name)) for name in sorted(fresh.models)},
    }
    log.info(
        "models reloaded: %s loaded, %s removed, %s refused", report["loaded"], report["removed"], sorted(fresh.refused)
    )
    return fresh, report
