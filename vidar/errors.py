"""The errors vidar raises for bad input: each names the problem and the fix."""

from __future__ import annotations


class VidarError(Exception):
    """Base class for user-facing errors; the CLI prints these on one line and exits with code 2."""


class ConfigError(VidarError):
    """A config value is missing, unknown or inconsistent."""


class DataError(VidarError):
    """A data file or folder is missing, corrupt, incomplete or empty."""


class PluginError(VidarError):
    """A plugin is unknown or fails to import."""


class TrainingError(VidarError):
    """Training cannot go on (for example, the loss became NaN)."""
