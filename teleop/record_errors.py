"""The errors `teleop record` reports."""


class RecordError(ValueError):
    """A recording request that cannot be carried out (bad scenario, clashing output)."""


class RecordWorkerError(RuntimeError):
    """A worker process died without reporting (killed, or crashed below Python)."""
