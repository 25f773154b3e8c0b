"""The manifest's `calibration` section: how `efiln calibrate` made a version's layout from a survey.

A model of its own beside efiln/bundle.py, which holds the rest of the
manifest's schema, so each stays one screenful of one job.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class CalibratedParameter(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    planned: float
    fitted: float
    std: float


class CalibrationModel(BaseModel):
    """How `efiln calibrate` made this version's layout from version `based_on`'s: the survey, the fit and
    its residuals (chi-square before and after, dof of the fitted), and what the survey could not separate."""

    model_config = ConfigDict(extra="forbid")
    based_on: int = Field(gt=0)
    survey_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    survey_readings: int = Field(gt=0)
    fit: list[str]
    parameters: list[CalibratedParameter]
    chi2_before: float
    chi2_after: float
    dof: float
    unseparated: list[dict[str, Any]] = []
    created: datetime
