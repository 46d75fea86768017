"""The FastAPI REST API (OpenAPI at /docs). Runs beside viser, its own port."""

from app.api.app import create_api

__all__ = ["create_api"]
