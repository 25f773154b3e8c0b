"""The client programs' tests run against a real service: the served models and the running server are the
service tests' own fixtures."""

from tests.service.conftest import models_dir  # noqa: F401  (a fixture, registered by being imported here)
