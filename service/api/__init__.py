"""HTTP API of the localization service (FastAPI): ``create_app(settings)``."""

from service.api.app import create_app

__all__ = ["create_app"]
