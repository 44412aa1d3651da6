"""Typed exceptions of relato_core."""

__all__ = ['RelatoError', 'ConfigError', 'DataError', 'RegistrationError', 'WeightsError']


class RelatoError(Exception):
    """Base of every error raised on purpose by relato."""


class ConfigError(RelatoError, ValueError):
    """A configuration value or file is invalid."""


class DataError(RelatoError, ValueError):
    """Input data (a cloud, a sequence folder, a bag) is missing or malformed."""


class RegistrationError(RelatoError):
    """Registration could not be attempted at all (as opposed to an untrusted result)."""


class WeightsError(RelatoError):
    """Model weights are missing or do not fit the configuration."""
