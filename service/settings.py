"""Every setting of the service, read once from `EFILN_*` environment variables."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EFILN_", env_file=None)

    models_dir: Path = Field(Path("models"), description="root of the bundles: <dir>/<name>/<version>/")
    default_model: str = Field("efiln", description="bundle name served when a request names none")
    max_rows: int = Field(100_000, gt=0, description="most readings in one request (413 beyond)")
    max_body_bytes: int = Field(32 * 1024 * 1024, gt=0, description="largest request body (413 beyond)")
    default_noise: float = Field(0.0, ge=0, description="relative noise assumed when a request states none")
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list, description="comma-separated allowed origins")
    log_level: str = Field("info", description="uvicorn and service log level")
    workers: int = Field(1, gt=0, description="uvicorn worker processes")
    batch_window_ms: float = Field(1.0, ge=0, le=100, description="how long small requests gather into one solver call")

    @field_validator("cors_origins", mode="before")
    @classmethod
    def split_origins(cls, value):
        if isinstance(value, str):
            return [v.strip() for v in value.split(",") if v.strip()]
        return value


@lru_cache
def get_settings() -> Settings:
    return Settings()
