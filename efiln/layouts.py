"""Electrode layouts: the presets, layout files, and the checks every layout passes.

A layout file (TOML or JSON) holds the medium, the electrodes and the domain:

    [medium]
    kind = "conductive"        # or "electrostatic" (with permittivity = ... F/m)
    conductivity = 4.0         # S/m: seawater

    [domain]                   # the box the vehicle works in, m
    min = [10, 10, 10]
    max = [110, 110, 110]

    [[electrodes]]
    position = [60, 60, 0]
    current = 20.0             # A (a charge in C for an electrostatic medium)

    [tolerances]               # optional: how well it is known, each a std (efiln calibrate's priors)
    position = 1.0             # m, each coordinate of each electrode
    current = 0.1              # relative, each electrode
    gain = 0.05                # relative, each sensor channel
    offset = 1e-6              # V/m, each sensor channel

    [sensor]                   # optional, written by efiln calibrate: reading = gain * E + offset
    gain = [1.02, 0.99, 1.0]
    offset = [0, 0, 0]

Refused (LayoutError): a malformed file; no electrodes; two electrodes at the
same place; an electrode inside the domain (the field is singular there);
all strengths zero (no field). Warned about: an electrode of zero strength
(it adds nothing), and in a conductive medium a net current that is not
zero (a real electrode array returns every ampere it drives; the model then
puts the return at infinity).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from efiln.bundle import DomainModel
from efiln.physics import MEDIA, Domain, Electrode, Layout, Sensor, Tolerances, paper_layout

SEAWATER_CONDUCTIVITY = 4.0  # S/m


class LayoutError(ValueError):
    """A layout that cannot be used, with what is wrong in words."""


class _Medium(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["electrostatic", "conductive"]
    permittivity: float | None = Field(None, gt=0)
    conductivity: float | None = Field(None, gt=0)

    @model_validator(mode="after")
    def constant_matches_kind(self):
        wanted, other = (
            ("permittivity", "conductivity") if self.kind == "electrostatic" else ("conductivity", "permittivity")
        )
        if getattr(self, wanted) is None:
            raise ValueError(f"a {self.kind} medium needs '{wanted}'")
        if getattr(self, other) is not None:
            raise ValueError(f"a {self.kind} medium has no '{other}'")
        return self


class _Electrode(BaseModel):
    model_config = ConfigDict(extra="forbid")
    position: tuple[float, float, float]
    charge: float | None = None
    current: float | None = None


class _Sensor(BaseModel):
    model_config = ConfigDict(extra="forbid")
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


class _Tolerances(BaseModel):
    model_config = ConfigDict(extra="forbid")
    position: float = Field(Tolerances.position, gt=0)
    current: float = Field(Tolerances.current, gt=0)
    gain: float = Field(Tolerances.gain, gt=0)
    offset: float = Field(Tolerances.offset, gt=0)


class LayoutFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    medium: _Medium
    electrodes: list[_Electrode] = Field(min_length=1)
    domain: DomainModel = DomainModel(**Domain().to_dict())
    sensor: _Sensor = _Sensor()
    tolerances: _Tolerances | None = None


def build(spec: LayoutFile) -> tuple[Layout, Domain]:
    constant_key, strength_key = MEDIA[spec.medium.kind]
    electrodes = []
    for i, e in enumerate(spec.electrodes):
        strength, wrong = (e.charge, e.current) if strength_key == "charge" else (e.current, e.charge)
        if strength is None or wrong is not None:
            raise LayoutError(f"electrode {i}: a {spec.medium.kind} medium gives each electrode a '{strength_key}'")
        electrodes.append(Electrode(e.position, strength))
    sensor = Sensor(spec.sensor.gain, spec.sensor.offset)
    if not all(np.isfinite(sensor.gain)) or 0.0 in sensor.gain or not all(np.isfinite(sensor.offset)):
        raise LayoutError(f"sensor: gains must be finite and non-zero, offsets finite; got {sensor.to_dict()}")
    tolerances = None if spec.tolerances is None else Tolerances(**spec.tolerances.model_dump())
    layout = Layout(tuple(electrodes), spec.medium.kind, getattr(spec.medium, constant_key), sensor, tolerances)
    return layout, Domain(spec.domain.min, spec.domain.max)


def check(layout: Layout, domain: Domain) -> list[str]:
    """Raise LayoutError for what cannot work; return warnings for what is odd."""
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    if not np.all(hi > lo):
        raise LayoutError(f"domain min {domain.min} must be below max {domain.max} on every axis")
    if not layout.electrodes:
        raise LayoutError("a layout needs at least one electrode")
    positions = layout.positions
    strengths = np.array([e.strength for e in layout.electrodes])
    if not (np.isfinite(positions).all() and np.isfinite(strengths).all() and np.isfinite(layout.constant)):
        raise LayoutError("positions, strengths and the medium's constant must be finite numbers")
    scale = float(np.max(hi - lo))
    for i in range(len(positions)):
        for j in range(i + 1, len(positions)):
            if np.linalg.norm(positions[i] - positions[j]) <= 1e-9 * scale:
                raise LayoutError(f"electrodes {i} and {j} are at the same place {tuple(positions[i])}")
    inside = np.flatnonzero(domain.contains(positions))
    if inside.size:
        raise LayoutError(
            f"electrode {int(inside[0])} at {tuple(positions[inside[0]])} is inside the domain "
            f"{domain.min}..{domain.max}: the field is singular there; move it out or shrink the domain"
        )
    if not np.any(strengths != 0):
        raise LayoutError("every electrode has zero strength: there is no field to localize in")
    warnings = [f"electrode {i} has zero strength and adds nothing" for i in np.flatnonzero(strengths == 0)]
    net = float(strengths.sum())
    if layout.medium == "conductive" and abs(net) > 1e-9 * np.abs(strengths).sum():
        warnings.append(
            f"the currents sum to {net:g} A, not 0: a real array returns every ampere it drives "
            "(the model puts the missing return electrode at infinity)"
        )
    return warnings


def paper() -> tuple[Layout, Domain]:
    """+1 C at (0,0,100) and -1 C at (0,0,0) in vacuum (the paper's Table II)."""
    return paper_layout(), Domain()


def paper_seawater() -> tuple[Layout, Domain]:
    """The paper's geometry as a current pair in seawater: +-20 A, sigma = 4 S/m.

    20 A gives about 0.16 mV/m at 50 m, well above the ~nV/m floor of marine
    electric-field sensors."""
    return Layout(
        (Electrode((0.0, 0.0, 100.0), 20.0), Electrode((0.0, 0.0, 0.0), -20.0)), "conductive", SEAWATER_CONDUCTIVITY
    ), Domain()


def seabed_hub() -> tuple[Layout, Domain]:
    """Four seabed electrodes, not on one line: a 20 A hub under the domain's centre
    and three returns 150-230 m away. Near the hub the field is a single source's,
    whose Jacobian is never singular, so no coordinate is unobservable anywhere in
    the domain (the paper's pair loses the azimuth on its whole midplane)."""
    electrodes = (
        Electrode((60.0, 60.0, 0.0), 20.0),
        Electrode((-90.0, -45.0, 0.0), -7.0),
        Electrode((240.0, -15.0, 0.0), -6.0),
        Electrode((15.0, 210.0, 0.0), -7.0),
    )
    return Layout(electrodes, "conductive", SEAWATER_CONDUCTIVITY), Domain()


PRESETS = {"paper": paper, "paper-seawater": paper_seawater, "seabed-hub": seabed_hub}


def load(name_or_path: str | Path) -> tuple[Layout, Domain, list[str]]:
    """A preset name or a .toml / .json layout file -> layout, domain, warnings."""
    if str(name_or_path) in PRESETS:
        layout, domain = PRESETS[str(name_or_path)]()
        return layout, domain, check(layout, domain)
    path = Path(name_or_path)
    if not path.is_file():
        raise LayoutError(f"{str(name_or_path)!r} is neither a layout preset ({', '.join(sorted(PRESETS))}) nor a file")
    try:
        data = tomllib.loads(path.read_text()) if path.suffix.lower() == ".toml" else json.loads(path.read_text())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise LayoutError(f"{path}: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'}: {exc}") from None
    try:
        spec = LayoutFile.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'file'}: {e['msg']}" for e in exc.errors())
        raise LayoutError(f"{path}: {problems}") from None
    layout, domain = build(spec)
    return layout, domain, check(layout, domain)


def to_file_dict(layout: Layout, domain: Domain) -> dict:
    """The layout file's content for a layout and domain (JSON- and TOML-ready)."""
    return {**layout.to_dict(), "domain": domain.to_dict()}
