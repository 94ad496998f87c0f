"""The config errors: one line a person can act on, naming the file and the key."""

from __future__ import annotations

import re

__all__ = ["ConfigError", "ConfigFileNotFoundError"]


class ConfigError(ValueError):
    """A config problem a person can fix; the message is one line naming the file and the key."""

    def __init__(self, message: str) -> None:
        # Tools print `error: <message>` as one line, so newlines from YAML or OS errors go.
        super().__init__(re.sub(r"\s*\n\s*", " ", str(message)).strip())

    def __str__(self) -> str:
        # Explicit, because a KeyError subclass (registry.UnknownModuleError) would repr() it.
        return str(self.args[0]) if self.args else ""


class ConfigFileNotFoundError(ConfigError, FileNotFoundError):
    """A config file or `_BASE_CONFIG_` that is not at any of the places tried."""
