"""Typed errors of the estimator package."""


class EstimatorError(Exception):
    """Base class of estimator errors."""


class UnknownEstimatorError(EstimatorError, KeyError):
    """No estimator is registered under that name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "unknown estimator"


class ModelFileError(EstimatorError):
    """A model file (safetensors + JSON config) is missing, corrupt or does not match."""


class ProtocolError(EstimatorError):
    """A message on the wire is malformed, of another version or has wrong shapes/values."""


class DatasetError(EstimatorError):
    """A dataset file is corrupt, foreign or of an unknown schema."""


class ServiceUnavailableError(EstimatorError):
    """The estimator service did not start, cannot be reached, or did not answer a command."""
