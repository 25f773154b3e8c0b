"""The settings: the tracking filter's as one nested group (EFILN_TRACK__<FIELD>), whose defaults are
the filter's own, and the nested delimiter changing the meaning of no other variable."""

import pytest
from pydantic import ValidationError
from pydantic_settings import SettingsConfigDict

from efiln.service.settings import Settings, TrackSettings
from efiln.tracking import FilterParams

# A value for every other setting, with "__" inside the values where a string may hold one.
OTHERS = {
    "EFILN_MODELS_DIR": "/srv/models",
    "EFILN_DEFAULT_MODEL": "seabed-hub",
    "EFILN_MAX_ROWS": "7",
    "EFILN_MAX_BODY_BYTES": "9000",
    "EFILN_DEFAULT_NOISE": "0.1",
    "EFILN_CORS_ORIGINS": "http://a, http://b__c",
    "EFILN_LOG_LEVEL": "debug",
    "EFILN_WORKERS": "2",
    "EFILN_SHUTDOWN_TIMEOUT_S": "3",
    "EFILN_MIGRATE_ON_START": "false",
    "EFILN_BATCH_WINDOW_MS": "1",
    "EFILN_INLINE_ROWS": "3",
    "EFILN_INLINE_BYTES": "5",
    "EFILN_DATABASE_URL": "postgresql+psycopg://u__x@h/db",
    "EFILN_API_KEYS": "k1__a,k2",
    "EFILN_ADMIN_KEYS": "a__1",
    "EFILN_PROTECT_READS": "true",
    "EFILN_INGEST_NOISE": "0.2",
    "EFILN_LOCALIZE_CONCURRENCY": "3",
    "EFILN_INGEST_CONCURRENCY": "4",
    "EFILN_INGEST_INLINE_BYTES": "6",
    "EFILN_STALE_AFTER_S": "5",
    "EFILN_VALID_MAX_STD": "2",
    "EFILN_SITE_ORIGIN": "10,20,30",
    "EFILN_SITE_HEADING_DEG": "45",
    "EFILN_SOURCE_SCALE": "seabed-hub=0.97,efiln__x=1.0",
    "EFILN_FIT_WINDOW": "50",
    "EFILN_FIT_MIN_READINGS": "10",
    "EFILN_DRIFT_CONFIDENCE": "0.99",
}


def test_the_track_settings_are_the_filters_parameters_with_its_defaults():
    track = Settings().track
    assert isinstance(track, TrackSettings) and isinstance(track, FilterParams)
    assert set(TrackSettings.model_fields) == set(FilterParams.model_fields) | {"reorder_s"}
    assert FilterParams(**track.model_dump(exclude={"reorder_s"})) == FilterParams()  # every default the filter's
    assert track.reorder_s == 30.0


def test_a_track_setting_is_one_nested_variable(monkeypatch):
    monkeypatch.setenv("EFILN_TRACK__GATE", "20")
    monkeypatch.setenv("EFILN_TRACK__REORDER_S", "5")
    track = Settings().track
    assert (track.gate, track.reorder_s) == (20.0, 5.0)
    assert track.model_dump(exclude={"gate", "reorder_s"}) == TrackSettings().model_dump(exclude={"gate", "reorder_s"})
    monkeypatch.setenv("EFILN_TRACK__RESET_AFTER", "0")  # the filter's own bounds hold
    with pytest.raises(ValidationError, match="reset_after"):
        Settings()


def test_a_misspelt_track_variable_stops_the_start(monkeypatch):
    monkeypatch.setenv("EFILN_TRACK__GATEE", "3")
    with pytest.raises(ValidationError, match="gatee"):
        Settings()


@pytest.mark.parametrize("name", ["EFILN_TRACK_GATE", "EFILN_TRACK_REORDER_S", "efiln_track_max_std"])
def test_a_track_variable_with_one_underscore_stops_the_start(monkeypatch, name):
    monkeypatch.setenv(name, "20")
    with pytest.raises(ValidationError, match="EFILN_TRACK__GATE"):
        Settings()


def test_the_nested_delimiter_changes_no_other_variable(monkeypatch):
    class Flat(Settings):
        model_config = SettingsConfigDict(env_nested_delimiter=None)

    for name, value in OTHERS.items():
        monkeypatch.setenv(name, value)
    assert not any("__" in name for name in Settings.model_fields)
    assert Flat.model_config["env_nested_delimiter"] is None and Settings.model_config["env_nested_delimiter"] == "__"
    nested, flat = Settings().model_dump(exclude={"track"}), Flat().model_dump(exclude={"track"})
    assert nested == flat
    assert nested["api_keys"] == ["k1__a", "k2"] and nested["database_url"] == OTHERS["EFILN_DATABASE_URL"]


def test_the_source_scale_setting_gives_each_model_its_own(monkeypatch):
    monkeypatch.setenv("EFILN_SOURCE_SCALE", " seabed-hub = 0.97, efiln=1.0 ,")
    settings = Settings()
    assert settings.source_scale_for("seabed-hub") == 0.97 and settings.source_scale_for("efiln") == 1.0
    assert settings.source_scale_for("other") is None  # nominal
    assert Settings(source_scale=None).source_scale_for("efiln") is None


@pytest.mark.parametrize("value", ["seabed-hub", "seabed-hub=0", "seabed-hub=-1", "=0.9", "a=nan", "a=inf", "a=x"])
def test_a_bad_source_scale_setting_stops_the_start(value):
    with pytest.raises(ValidationError, match="source_scale"):
        Settings(source_scale=value)


@pytest.mark.parametrize(
    "values", [{"fit_window": 0}, {"fit_min_readings": 0}, {"drift_confidence": 1.0}, {"drift_confidence": 0.3}]
)
def test_the_drift_settings_are_bounded(values):
    with pytest.raises(ValidationError):
        Settings(**values)
