"""irfix service: CLI, localization engine and HTTP API."""
