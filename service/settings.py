"""Every setting of the service, read once from `EFILN_*` environment variables."""

from __future__ import annotations

import json
import math
import os
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal, cast

import numpy as np
from pydantic import ConfigDict, Field, PrivateAttr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from efiln.attitude import Attitude, quaternion_euler
from efiln.geo import Site
from efiln.solver import DEFAULT_VALID_MAX_STD
from efiln.tracking import FilterParams


class TrackSettings(FilterParams):
    """The tracking filter's parameters (their defaults are FilterParams' own), and how far back in time a
    reading may arrive and still be filtered in order."""

    model_config = ConfigDict(extra="forbid")  # a misspelt EFILN_TRACK__* stops the start, not ignored

    reorder_s: float = Field(
        30.0,
        ge=0,
        description="a reading at most this many seconds older than the filter's newest is filtered in time "
        "order (the filter reruns from before it and the filtered fixes after it are replaced); an older one is "
        "stored raw and flagged late; 0: every older reading is late",
    )


class Settings(BaseSettings):
    # EFILN_TRACK__GATE sets track.gate: the one nested group, so "__" splits no other name.
    model_config = SettingsConfigDict(env_prefix="EFILN_", env_file=None, env_nested_delimiter="__")

    models_dir: Path = Field(Path("models"), description="root of the bundles: <dir>/<name>/<version>/")
    default_model: str = Field("efiln", description="bundle name served when a request names none")
    max_rows: int = Field(100_000, gt=0, description="most readings in one request (413 beyond)")
    max_body_bytes: int = Field(32 * 1024 * 1024, gt=0, description="largest request body (413 beyond)")
    default_noise: float = Field(0.0, ge=0, description="relative noise assumed when a request states none")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="comma-separated allowed origins"
    )
    log_level: str = Field("info", description="uvicorn and service log level")
    lane: bool = Field(
        True,
        description="serve POST /v1/localize and ingest past the framework's per-request layers, with the same "
        "answers and metrics (lane.py); off while cors_origins is set",
    )
    workers: int = Field(1, gt=0, description="uvicorn worker processes")
    shutdown_timeout_s: float = Field(
        30.0, gt=0, description="on SIGTERM, how long requests in flight may take to finish"
    )
    grpc_port: int | None = Field(
        None,
        ge=0,
        le=65535,
        description="port of the open inference protocol over gRPC (inference.GRPCInferenceService and the gRPC "
        "health service), served in the same process beside HTTP; 0 or unset: off (`efiln serve --grpc-port`)",
    )
    grpc_host: str = Field(
        "127.0.0.1", description="address the gRPC port listens on (`efiln serve` sets it to its --host)"
    )
    migrate_on_start: bool = Field(
        True,
        description="bring the store's schema to this code's revision on first contact, under a lock; false: "
        "only check it, and answer ingest 503 until `efiln db upgrade` has run (a one-shot job per deployment)",
    )
    batch_window_ms: float = Field(
        0.0,
        ge=0,
        le=100,
        description="how long small requests wait for others to share one solver call; 0: those that reach it in "
        "the same turn of the event loop (a timed window leaves the loop idle while a burst's last requests wait)",
    )
    inline_rows: int = Field(
        64,
        ge=0,
        description="requests of up to this many readings are batched and solved on the event loop (under a "
        "millisecond each); larger ones are solved in a worker thread of their own",
    )
    inline_bytes: int = Field(
        4096,
        ge=0,
        description="bodies up to this size are parsed on the event loop; larger ones are parsed, solved and "
        "encoded whole in a worker thread (see localize_concurrency), so the loop stays free for small requests",
    )
    database_url: str = Field(
        "sqlite:///efiln.sqlite3", description="the store: a SQLite file (default) or postgresql+psycopg://user@host/db"
    )
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="comma-separated keys; when set, ingest needs one"
    )
    admin_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="comma-separated keys for the admin routes (reload, pin default); none: those routes are off",
    )
    protect_reads: bool = Field(False, description="with api_keys set, reads of targets need a key too")
    ingest_noise: float = Field(
        0.05,
        ge=0,
        le=1,
        description="relative noise ingest assumes when a batch states none (the filter needs an error bar)",
    )
    track: TrackSettings = Field(
        default_factory=TrackSettings,
        description="the tracking filter and its reorder window, one variable a field: EFILN_TRACK__GATE, ...",
    )
    localize_concurrency: int = Field(
        2,
        ge=1,
        description="large localize or v2 infer requests (bodies over inline_bytes, or over inline_rows readings) "
        "solved at once in worker threads; more wait their turn",
    )
    ingest_active: int = Field(
        1,
        ge=1,
        description="ingest batches worked on at once in a process, from decoding the body until the commit is "
        "queued (the commits overlap); more wait their turn, so that health checks and small requests do not "
        "queue behind a fleet's batches",
    )
    ingest_queue_s: float = Field(
        0.5,
        gt=0,
        description="the longest an ingest batch waits, for its turn (ingest_active) and then for its target's "
        "earlier batch to commit; past it, 429 with Retry-After, nothing stored",
    )
    ingest_concurrency: int = Field(
        2,
        ge=1,
        description="ingest batches over ingest_inline_bytes decoded, planned and read from the store at once in "
        "worker threads; more wait their turn (concurrent batches on few cores fight over the GIL); they are "
        "solved under localize_concurrency, as every route that localizes, and their writes queue for the "
        "store, which on SQLite commits all queued at once",
    )
    ingest_inline_bytes: int = Field(
        16384,
        ge=0,
        description="ingest bodies up to this size are localized and filtered on the event loop, and only "
        "their writes leave it (cheaper than handing the GIL between threads); larger ones in worker threads",
    )
    stale_after_s: float = Field(10.0, gt=0, description="dashboard: a target with no fix for this long is drawn stale")
    valid_max_std: float = Field(
        DEFAULT_VALID_MAX_STD,
        gt=0,
        description="a fix is valid only if its std is at most this on every axis, m (and it is in the domain, "
        "converged and consistent: efiln.solver.valid)",
    )
    site_origin: str | None = Field(
        None,
        description="'lat,lon,depth' of the local origin (degrees WGS84, degrees, m below the surface), the site of "
        "every model: answers then carry geo and take depth; unset: local coordinates only",
    )
    site_heading_deg: float = Field(
        0.0,
        description="bearing of the local x axis, degrees clockwise from true north (y is 90 degrees "
        "counter-clockwise from x, z up)",
    )
    site_file: Path | None = Field(
        None,
        description='JSON {"model name": {"lat", "lon", "depth", "heading_deg"}}: per-model sites, overriding '
        "site_origin for those names",
    )
    sensor_mount: str = Field(
        "0,0,0",
        description="'roll,pitch,yaw' of the field sensor's axes in the vehicle's body (FRD) frame, degrees "
        "(m_body = R_mount m_sensor); 0,0,0: the sensor's axes are the body's",
    )
    attitude_std_deg: str = Field(
        "0.5,0.5,2",
        description="the attitude's error, std of roll, pitch and yaw in degrees ('r,p,y', or one number for all "
        "three), where a body-frame reading or aiding sample states none",
    )
    aiding_max_gap_s: float = Field(
        0.5,
        ge=0,
        allow_inf_nan=False,
        description="a body-frame reading takes the target's aiding (attitude, depth) at most this far past the "
        "newest (or before the oldest) aiding sample, s; beyond, it has none",
    )
    source_scale: str | None = Field(
        None,
        description="'name=scale,...': each model's source scale (the transmitter's measured over its nominal "
        "current), used where a request states none, e.g. 'seabed-hub=0.97,efiln=1.0'; unset: nominal",
    )
    fit_window: int = Field(
        500, ge=1, description="drift: how many of each model version's latest depth-aided readings are judged"
    )
    fit_min_readings: int = Field(
        30, ge=1, description="drift: readings the window must hold before it may call a drift"
    )
    drift_confidence: float = Field(
        0.999,
        gt=0.5,
        lt=1,
        description="drift: the window's chi-square must pass its quantile at this confidence to call a drift",
    )
    stream_poll_s: float = Field(
        0.25,
        gt=0,
        le=60,
        description="streams: how often a process with a stream open reads every target's cursor from the store, "
        "s (what brings another replica's fixes; this replica's own arrive at once)",
    )
    max_streams: int = Field(256, ge=1, description="streams open at once in one process (429 beyond)")
    stream_send_timeout_s: float = Field(
        10.0, gt=0, description="a stream whose client has not taken an event for this long is closed, s"
    )
    ugps_targets: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="comma-separated target ids served the Water Linked Underwater GPS API under /ugps/{target}/api "
        "(docs/ugps.md), its reads and PUTs without a key; none: every /ugps path is a 404",
    )
    ugps_max_age_s: float = Field(
        3.0,
        gt=0,
        allow_inf_nan=False,
        description="UGPS API: a fix (or a heading) older than this, s, is no longer current (position_valid false)",
    )
    ugps_compass: Literal["static", "onboard", "external"] = Field(
        "static", description="UGPS API: the compass config/generic reports (the site's heading is static)"
    )
    ugps_level_std_deg: float = Field(
        10.0,
        ge=0,
        allow_inf_nan=False,
        description="UGPS API: a heading PUT is stored as an attitude with roll and pitch 0 and this std, degrees",
    )
    _sites: dict[str, Site] = PrivateAttr(default_factory=dict)
    _source_scales: dict[str, float] = PrivateAttr(default_factory=dict)
    _site: Site | None = PrivateAttr(None)
    _mount: tuple[float, float, float] = PrivateAttr((0.0, 0.0, 0.0))
    _attitude_std: tuple[float, float, float] = PrivateAttr((0.5, 0.5, 2.0))

    @field_validator("cors_origins", "api_keys", "admin_keys", "ugps_targets", mode="before")
    @classmethod
    def split_commas(cls, value):
        if isinstance(value, str):
            return [v.strip() for v in value.split(",") if v.strip()]
        return value

    @model_validator(mode="after")
    def load_sites(self) -> Settings:
        """The sites, checked once at start: a bad origin or site file stops the service with the reason."""
        if self.site_origin is not None:
            self._site = Site.parse(self.site_origin, self.site_heading_deg)
        if self.site_file is not None:
            try:
                entries = json.loads(self.site_file.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"site file {self.site_file}: {exc}") from None
            if not isinstance(entries, dict):
                raise ValueError(f'site file {self.site_file}: expected {{"model name": {{"lat", ...}}}}')
            self._sites = {str(name): Site.from_dict(entry) for name, entry in entries.items()}
        return self

    @model_validator(mode="after")
    def load_source_scales(self) -> Settings:
        """source_scale parsed once at start: a bad entry stops the service with the reason."""
        for entry in filter(None, (e.strip() for e in (self.source_scale or "").split(","))):
            name, sep, value = (part.strip() for part in entry.partition("="))
            try:
                scale = float(value)
            except ValueError:
                scale = math.nan
            if not (sep and name and math.isfinite(scale) and scale > 0):
                raise ValueError(f"source_scale {entry!r}: expected 'model name=scale' with a scale > 0")
            self._source_scales[name] = scale
        return self

    @model_validator(mode="after")
    def load_attitude(self) -> Settings:
        """The mount and the default attitude error, checked once at start (a bad value stops the service)."""
        self._mount = _angles(self.sensor_mount, "sensor_mount", "'roll,pitch,yaw' in degrees", one=False)
        std = _angles(self.attitude_std_deg, "attitude_std_deg", "'roll,pitch,yaw' std in degrees, or one number")
        if min(std) < 0:
            raise ValueError(f"attitude_std_deg {self.attitude_std_deg!r}: a std is >= 0")
        self._attitude_std = std
        return self

    @model_validator(mode="after")
    def track_names_nested(self) -> Settings:
        """A variable such as EFILN_TRACK_GATE names no setting and would go unread: refused, naming the
        nested one that does (two underscores)."""
        unread = sorted(k for k in os.environ if k.upper().startswith("EFILN_TRACK_") and k[12:13] != "_")
        if unread:
            raise ValueError(f"{', '.join(unread)}: the track settings are nested, e.g. EFILN_TRACK__GATE")
        return self

    @property
    def has_sites(self) -> bool:
        """Some model has a site (the default origin, or one of the site file's)."""
        return self._site is not None or bool(self._sites)

    def site_for(self, model: str) -> Site | None:
        """The site of a model name, or of a fix's model label `name@version` (its own from the site file,
        else the default), or None."""
        private = self._private()
        return private["_sites"].get(model.rpartition("@")[0] or model, private["_site"])

    def source_scale_for(self, model: str) -> float | None:
        """A model name's source scale from the setting source_scale; None: nominal (none set)."""
        return self._private()["_source_scales"].get(model)

    def _private(self) -> dict[str, Any]:
        """The private attributes in one slot read: pydantic's __getattr__, name by name, costs a small
        request's site and scale lookups ~10 µs."""
        return cast(dict[str, Any], self.__pydantic_private__)

    @property
    def mount_deg(self) -> tuple[float, float, float]:
        """sensor_mount parsed: the sensor's [roll, pitch, yaw] in the body frame, degrees."""
        return self._mount

    @property
    def attitude_std(self) -> tuple[float, float, float]:
        """attitude_std_deg parsed: the default [roll, pitch, yaw] std, degrees."""
        return self._attitude_std

    def attitude_for(
        self,
        model: str,
        degrees: np.ndarray | None = None,
        std_deg: np.ndarray | None = None,
        quaternions: np.ndarray | None = None,
    ) -> Attitude:
        """The attitude of a batch for a model name: (N, 3) [roll, pitch, yaw] degrees, or (N, 4) quaternions
        [w, x, y, z] (NaN rows either way: layout-frame readings), their std in degrees ((N, 3) or (3,), NaN
        where none is stated: the default), the mount and the model's site heading (0 without a site).
        Raises efiln.attitude.AttitudeError."""
        if quaternions is not None:
            q = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
            rows = ~np.isnan(q).any(axis=1)
            degrees = np.full((len(q), 3), np.nan)
            degrees[rows] = np.degrees(quaternion_euler(q[rows]))
        if degrees is None:
            raise TypeError("attitude_for needs degrees or quaternions")
        std = np.broadcast_to(
            np.asarray(self._attitude_std if std_deg is None else std_deg, dtype=np.float64), (len(degrees), 3)
        )
        std = np.where(np.isnan(std), np.asarray(self._attitude_std), std)
        site = self.site_for(model)
        return Attitude.from_degrees(degrees, std, self._mount, 0.0 if site is None else site.heading_deg)


def _angles(text: str, name: str, shape: str, one: bool = True) -> tuple[float, float, float]:
    """Three finite numbers from 'a,b,c' (or one for all three where `one`)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) == 1 and one:
        values *= 3
    if len(values) != 3 or not all(map(np.isfinite, values)):
        raise ValueError(f"{name} {text!r}: expected {shape}")
    return values[0], values[1], values[2]


@lru_cache
def get_settings() -> Settings:
    return Settings()
