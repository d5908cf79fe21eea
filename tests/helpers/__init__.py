"""Shared test code: scenes, tiny models, tolerances, the CLI environment, where ../shared lies."""
