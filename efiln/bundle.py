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
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator
from safetensors.numpy import load as load_safetensors
from safetensors.numpy import save as save_safetensors

from efiln import __version__
from efiln.calibration import CalibrationModel
from efiln.network import (
    ACTIVATIONS,
    AMORTIZED_PREFIX,
    INPUT_TRANSFORMS,
    AmortizedPredictor,
    Architecture,
    MinMax,
    Predictor,
    layer_names,
)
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


class AmortizedNormalizationModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    features: ScaleModel
    noise: ScaleModel  # of log10(relative noise level), one column
    positions: ScaleModel


class AmortizedModel(BaseModel):
    """An optional amortized posterior head: a second network, trained on noisy readings.

    It answers, for a reading at a stated relative noise level inside
    `noise_levels` (and a noise floor inside `noise_floor`, with a depth only
    if `depth`), the per-axis posterior median under a uniform prior on the
    domain (`estimate`), as the minimizer of its `loss`. Its tensors are in
    the bundle's weights file under the prefix `amortized.`; the first layer
    takes the input transform's features and one noise column.
    """

    model_config = ConfigDict(extra="forbid")
    noise_levels: tuple[float, float]  # relative levels, inclusive
    noise_floor: tuple[float, float] = (0.0, 0.0)  # V/m: absolute floors it was trained for
    depth: bool = False  # whether it was trained with a measured depth
    estimate: Literal["posterior-median"] = "posterior-median"
    loss: Literal["l1"] = "l1"
    std: Literal["cramer-rao"] = "cramer-rao"  # where its std comes from: the Cramer-Rao covariance at the answer
    architecture: ArchitectureModel
    normalization: AmortizedNormalizationModel
    training: dict[str, Any] = {}

    @field_validator("noise_levels", "noise_floor")
    @classmethod
    def ordered_range(cls, value: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
        lo, hi = value
        if not (0 <= lo <= hi and np.isfinite(hi)):
            raise ValueError(f"{info.field_name} must be [lo, hi] with 0 <= lo <= hi, finite; got {list(value)}")
        if info.field_name == "noise_levels" and lo == 0:
            raise ValueError("noise_levels must start above 0 (the head is conditioned on the log of the level)")
        return value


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
    amortized: AmortizedModel | None = None  # absent from bundles without a head
    calibration: CalibrationModel | None = None  # absent from bundles no survey made

    def to_json(self) -> str:
        """The manifest file's text; a bundle without a head (a calibration) has no `amortized` (`calibration`) key."""
        exclude = {k for k in ("amortized", "calibration") if getattr(self, k) is None}
        return self.model_dump_json(indent=2, exclude=exclude) + "\n"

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
    amortized: AmortizedPredictor | None = None  # the manifest's `amortized` head, when it has one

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
    amortized: AmortizedModel | None = None,
    amortized_tensors: dict[str, np.ndarray] | None = None,
    calibration: CalibrationModel | None = None,
) -> Path:
    """Write a new version of `name` under `models_root` and return its path.

    With `amortized` (the head's manifest section) and `amortized_tensors`
    (its layers by layer_names, unprefixed), the head is written beside the
    network, its tensors prefixed `amortized.` in the same weights file;
    `calibration` is the manifest's section of that name.
    The bundle is assembled in a hidden temporary folder and renamed into
    place, so a reader never sees half a bundle and two writers never share a
    version number.
    """
    if (amortized is None) != (amortized_tensors is None):
        raise ValueError("an amortized head needs both its manifest section and its tensors")
    everything = dict(tensors)
    if amortized is not None and amortized_tensors is not None:
        head_arch = Architecture(**amortized.architecture.model_dump())
        problem = misfit_tensors(amortized_tensors, head_arch, head_arch.inputs + 1)
        if problem:
            raise ValueError(f"the amortized head's tensors do not fit its architecture: {problem}")
        everything.update({AMORTIZED_PREFIX + k: v for k, v in amortized_tensors.items()})
    name_dir = Path(models_root) / name
    name_dir.mkdir(parents=True, exist_ok=True)
    weights = save_safetensors({k: np.ascontiguousarray(v) for k, v in everything.items()})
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
            amortized=amortized,
            calibration=calibration,
        )
        (staging / MANIFEST).write_text(manifest.to_json())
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
    head = {k[len(AMORTIZED_PREFIX) :]: v for k, v in tensors.items() if k.startswith(AMORTIZED_PREFIX)}
    if manifest.amortized is not None:
        tensors = {k: v for k, v in tensors.items() if not k.startswith(AMORTIZED_PREFIX)}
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
        amortized=None if manifest.amortized is None else amortized_head(path, manifest.amortized, head),
    )


def amortized_head(path: Path, section: AmortizedModel, tensors: dict[str, np.ndarray]) -> AmortizedPredictor:
    """The manifest's amortized head on its tensors (unprefixed), checked; BundleError naming a misfit."""
    arch = Architecture(**section.architecture.model_dump())
    problem = misfit_tensors(tensors, arch, arch.inputs + 1)
    if problem:
        raise BundleError(f"{path / WEIGHTS}: the amortized head's weights do not fit its architecture: {problem}")
    scales = {k: MinMax.from_dict(v.model_dump()) for k, v in section.normalization}
    if len(scales["features"].min) != arch.inputs or len(scales["noise"].min) != 1 or len(scales["positions"].min) != 3:
        raise BundleError(f"{path}: the amortized head's normalization does not match its architecture")
    return AmortizedPredictor(
        tensors,
        arch,
        scales["features"],
        scales["noise"],
        scales["positions"],
        section.noise_levels,
        section.noise_floor,
        section.depth,
    )


def misfit_tensors(tensors: dict[str, np.ndarray], arch: Architecture, inputs: int | None = None) -> str | None:
    """What keeps `tensors` from being the network `arch` describes (with `inputs` columns in), or None."""
    sizes = [arch.inputs if inputs is None else inputs] + [arch.width] * (arch.hidden_layers + 1) + [3]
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
    tmp.write_text(manifest.to_json())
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
