"""Python-file configs in the LazyConfig style: record calls now, make them later."""
from .instantiate import instantiate, locate
from .lazy import ConfigKeyError, ConfigOverrideError, LazyCall, LazyConfig

__all__ = ["ConfigKeyError", "ConfigOverrideError", "LazyCall", "LazyConfig", "instantiate", "locate"]
