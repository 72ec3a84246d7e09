"""One exception root for the whole package; each layer raises its own subclass."""


class CompanionError(Exception):
    """Root of every error companion raises on purpose."""


class ModelError(CompanionError, ValueError):
    """A model file or model arrays that cannot be used: missing, truncated, wrong version,
    shapes that disagree, NaN weights. The message names the file and the problem."""


class ConfigError(CompanionError, ValueError):
    """A setting that cannot be honoured: an unknown or unavailable instruction set, say."""


class InputError(CompanionError, ValueError):
    """Arrays handed to the predictor that have the wrong dtype, shape or layout."""


class SourceError(CompanionError):
    """A telemetry source (:mod:`companion.io.sources`) that cannot be opened or stopped
    delivering: the service logs it and makes the source anew after a backoff."""


class CanBusError(SourceError):
    """A CAN bus that cannot be opened or read: a malformed spec, a missing or down interface, a
    missing driver. The message says what to do about it."""
