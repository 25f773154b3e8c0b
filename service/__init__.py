"""Online half: the FastAPI localization service."""
