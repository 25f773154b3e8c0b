"""Model bundles: `models/<name>/<version>/{manifest.json, weights.safetensors}`.

No pickle anywhere: weights are safetensors, everything else is JSON. Loading
checks the manifest against its schema and the weights against the sha256 the
manifest records, and names what is wrong. A version, once written, keeps its
weights; `efiln evaluate` may add metrics and a report beside them.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator
from safetensors.numpy import load as load_safetensors
from safetensors.numpy import save as save_safetensors

from efiln import __version__
from efiln.network import ACTIVATIONS, INPUT_TRANSFORMS, Architecture, MinMax, Predictor, layer_names
from efiln.physics import Domain, Layout

MANIFEST = "manifest.json"
WEIGHTS = "weights.safetensors"
FORMAT = 1


class BundleError(Exception):
    """A bundle that cannot be used, with the reason in the message."""


class ScaleModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    min: list[float]
    max: list[float]
    symmetric: bool = False  # scaled to [-1, 1] rather than [0, 1]


class NormalizationModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    features: ScaleModel
    positions: ScaleModel


class ArchitectureModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    input_transform: str
    width: int = Field(gt=0)
    hidden_layers: int = Field(ge=0)
    activation: str

    @field_validator("input_transform", "activation")
    @classmethod
    def known_choice(cls, value: str, info: ValidationInfo) -> str:
        name = info.field_name or ""
        options: dict[str, dict] = {"input_transform": INPUT_TRANSFORMS, "activation": ACTIVATIONS}
        choices = options[name]
        if value not in choices:
            raise ValueError(f"unknown {name.replace('_', ' ')} {value!r}; expected one of {sorted(choices)}")
        return value


class DomainModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    min: tuple[float, float, float]
    max: tuple[float, float, float]


class Manifest(BaseModel):
    """What `manifest.json` holds; its schema is checked on every load."""

    model_config = ConfigDict(extra="forbid")
    format: int = FORMAT
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    version: int = Field(gt=0)
    created: datetime
    layout: dict[str, Any]
    domain: DomainModel
    normalization: NormalizationModel
    architecture: ArchitectureModel
    training: dict[str, Any]
    metrics: dict[str, Any] = {}
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    code_version: str

    @field_validator("format")
    @classmethod
    def known_format(cls, value: int) -> int:
        if value != FORMAT:
            raise ValueError(f"bundle format {value} is not supported (this code reads {FORMAT})")
        return value

    @field_validator("layout")
    @classmethod
    def valid_layout(cls, value: dict) -> dict:
        try:
            Layout.from_dict(value)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"layout is not valid: {exc!r}") from exc
        return value


@dataclass
class Bundle:
    """A loaded, verified bundle, ready to predict."""

    path: Path
    manifest: Manifest
    predictor: Predictor
    layout: Layout
    domain: Domain

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def version(self) -> int:
        return self.manifest.version


def code_version() -> str:
    """Package version, plus the git commit when run from a checkout."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).parent,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"{__version__}+{commit}" if commit else __version__


def existing_versions(name_dir: Path) -> list[int]:
    if not name_dir.is_dir():
        return []
    return sorted(int(p.name) for p in name_dir.iterdir() if is_version(p.name) and p.is_dir())


def save_bundle(
    models_root: Path,
    name: str,
    tensors: dict[str, np.ndarray],
    arch: Architecture,
    feature_scale: MinMax,
    position_scale: MinMax,
    layout: Layout,
    domain: Domain,
    training: dict,
    metrics: dict | None = None,
    extra_files: dict[str, bytes] | None = None,
) -> Path:
    """Write a new version of `name` under `models_root` and return its path.

    The bundle is assembled in a hidden temporary folder and renamed into
    place, so a reader never sees half a bundle and two writers never share a
    version number.
    """
    name_dir = Path(models_root) / name
    name_dir.mkdir(parents=True, exist_ok=True)
    weights = save_safetensors({k: np.ascontiguousarray(v) for k, v in tensors.items()})
    staging = name_dir / f".staging-{uuid.uuid4().hex}"
    staging.mkdir()
    (staging / WEIGHTS).write_bytes(weights)
    for filename, content in (extra_files or {}).items():
        (staging / filename).write_bytes(content)
    while True:
        version = max(existing_versions(name_dir), default=0) + 1
        manifest = Manifest(
            name=name,
            version=version,
            created=datetime.now(UTC).replace(microsecond=0),
            layout=layout.to_dict(),
            domain=DomainModel(**domain.to_dict()),
            normalization=NormalizationModel(
                features=ScaleModel(**feature_scale.to_dict()),
                positions=ScaleModel(**position_scale.to_dict()),
            ),
            architecture=ArchitectureModel(**arch.__dict__),
            training=training,
            metrics=metrics or {},
            sha256=hashlib.sha256(weights).hexdigest(),
            code_version=code_version(),
        )
        (staging / MANIFEST).write_text(manifest.model_dump_json(indent=2) + "\n")
        try:
            os.rename(staging, name_dir / str(version))
            return name_dir / str(version)
        except OSError:
            if not (name_dir / str(version)).exists():
                raise  # not a lost race: a real file-system error


def read_manifest(path: Path) -> Manifest:
    manifest_path = Path(path) / MANIFEST
    try:
        raw = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        raise BundleError(f"{path}: no {MANIFEST}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{manifest_path}: not valid JSON ({exc})") from None
    try:
        return Manifest.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'manifest'}: {e['msg']}" for e in exc.errors())
        raise BundleError(f"{manifest_path}: schema check failed: {problems}") from None


def load_bundle(path: Path | str) -> Bundle:
    """Load and verify one bundle folder; raise BundleError naming any fault."""
    path = Path(path)
    manifest = read_manifest(path)
    if is_version(path.name) and int(path.name) != manifest.version:
        raise BundleError(f"{path}: folder says version {path.name}, manifest says {manifest.version}")
    try:
        weights = (path / WEIGHTS).read_bytes()
    except FileNotFoundError:
        raise BundleError(f"{path}: no {WEIGHTS}") from None
    digest = hashlib.sha256(weights).hexdigest()
    if digest != manifest.sha256:
        raise BundleError(
            f"{path / WEIGHTS}: sha256 {digest[:12]}... does not match the manifest's "
            f"{manifest.sha256[:12]}... (truncated or tampered weights)"
        )
    arch = Architecture(**manifest.architecture.model_dump())
    try:
        tensors = load_safetensors(weights)
    except Exception as exc:  # safetensors raises several types for a damaged file
        raise BundleError(f"{path / WEIGHTS}: not readable safetensors: {exc}") from None
    problem = misfit_tensors(tensors, arch)
    if problem:
        raise BundleError(f"{path / WEIGHTS}: weights do not fit the architecture: {problem}")
    feature_scale = MinMax.from_dict(manifest.normalization.features.model_dump())
    position_scale = MinMax.from_dict(manifest.normalization.positions.model_dump())
    if len(feature_scale.min) != arch.inputs or len(position_scale.min) != 3:
        raise BundleError(f"{path}: normalization statistics do not match the architecture")
    return Bundle(
        path=path,
        manifest=manifest,
        predictor=Predictor(tensors, arch, feature_scale, position_scale),
        layout=Layout.from_dict(manifest.layout),
        domain=Domain.from_dict(manifest.domain.model_dump()),
    )


def misfit_tensors(tensors: dict[str, np.ndarray], arch: Architecture) -> str | None:
    """What keeps `tensors` from being the network `arch` describes, or None."""
    sizes = [arch.inputs] + [arch.width] * (arch.hidden_layers + 1) + [3]
    expected: dict[str, tuple[int, ...]] = {}
    for (weight, bias), fan_in, fan_out in zip(layer_names(arch), sizes, sizes[1:], strict=False):
        expected[weight], expected[bias] = (fan_out, fan_in), (fan_out,)
    if set(tensors) != set(expected):
        missing, unexpected = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
        return f"missing {missing}, unexpected {unexpected}"
    for name, shape in expected.items():
        if tensors[name].shape != shape:
            return f"{name} has shape {tensors[name].shape}, the architecture needs {shape}"
        if tensors[name].dtype.kind != "f":
            return f"{name} is {tensors[name].dtype}, not floating point"
    return None


def update_metrics(path: Path, metrics: dict) -> Manifest:
    """Merge evaluation figures into a bundle's manifest (atomically)."""
    manifest = read_manifest(path)
    manifest.metrics.update(metrics)
    tmp = Path(path) / f".{MANIFEST}.{uuid.uuid4().hex}"
    tmp.write_text(manifest.model_dump_json(indent=2) + "\n")
    os.replace(tmp, Path(path) / MANIFEST)
    return manifest


def is_version(text: str) -> bool:
    """A plain decimal version number: ASCII digits only ("²".isdigit() is true
    and int() refuses it) and short enough for int() and for SQL integers."""
    return text.isascii() and text.isdigit() and len(text) <= 18


def find_bundles(models_root: Path | str) -> list[Path]:
    """Every `<root>/<name>/<version>/` folder that has a manifest."""
    root = Path(models_root)
    if not root.is_dir():
        return []
    return sorted(
        (p for p in root.glob("*/*") if is_version(p.name) and (p / MANIFEST).is_file()),
        key=lambda p: (p.parent.name, int(p.name)),
    )
