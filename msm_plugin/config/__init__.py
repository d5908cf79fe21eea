"""Python-file configs in the LazyConfig style: record calls now, make them later."""
from .instantiate import instantiate, locate
from .lazy import YAML_TARGETS, ConfigFileError, ConfigKeyError, ConfigOverrideError, LazyCall, LazyConfig

__all__ = [
    "ConfigFileError",
    "ConfigKeyError",
    "ConfigOverrideError",
    "LazyCall",
    "LazyConfig",
    "YAML_TARGETS",
    "instantiate",
    "locate",
]
