"""The bundles the service answers with: every verified version of every name.

A request picks one with "model": "name" (that name's default version) or
"name@version"; no "model" means the default name's default version. The
default version of a name is its newest.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from efiln import physics
from efiln.bundle import Bundle, BundleError, find_bundles, load_bundle
from efiln.solver import Localizer

log = logging.getLogger("efiln.registry")


class UnknownModel(LookupError):
    """No bundle answers to that name or version (404)."""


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


@dataclass
class Registry:
    default_name: str
    models: dict[str, dict[int, Served]] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)  # bundle path -> why

    @classmethod
    def scan(cls, models_dir: Path, default_name: str) -> "Registry":
        """Load and verify every bundle under `models_dir`; log and skip bad ones."""
        registry = cls(default_name)
        for path in find_bundles(models_dir):
            try:
                bundle = load_bundle(path)
            except BundleError as exc:
                registry.refused[str(path)] = str(exc)
                log.error("refused bundle %s: %s", path, exc)
                continue
            registry.models.setdefault(bundle.name, {})[bundle.version] = Served(bundle, Localizer.from_bundle(bundle))
            log.info("loaded bundle %s@%s from %s", bundle.name, bundle.version, path)
        return registry

    def default_version(self, name: str) -> int:
        return max(self.models[name])

    def resolve(self, selector: str | None) -> Served:
        """'name', 'name@version' or None (the default) -> the served bundle."""
        name, _, version = (selector or self.default_name).partition("@")
        versions = self.models.get(name)
        if not versions:
            raise UnknownModel(f"no model named {name!r}; known: {sorted(self.models)}")
        if not version:
            return versions[self.default_version(name)]
        if not version.isdigit() or int(version) not in versions:
            raise UnknownModel(f"model {name!r} has no version {version!r}; known: {sorted(versions, reverse=True)}")
        return versions[int(version)]

    @property
    def ready(self) -> bool:
        return self.default_name in self.models

    def warm(self) -> None:
        """Run the default bundle once, so the first request pays no start-up cost."""
        served = self.resolve(None)
        centre = (np.asarray(served.bundle.domain.min) + np.asarray(served.bundle.domain.max)) / 2
        served.localizer.localize(physics.field(served.bundle.layout, centre[None]), refine=True, noise=0.05)
