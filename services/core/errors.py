"""The project's exception tree. Edges translate these: the API into HTTP responses, workers
into failed stage rows. Infeasible results are data, not exceptions (see STYLE.md)."""

from __future__ import annotations


class DreamError(Exception):
    """Base of every error this project raises on purpose."""


class InvalidInput(DreamError):
    """The caller sent something we cannot use. Maps to HTTP 422; never retried."""

    def __init__(self, message: str, *, errors: list[dict] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.errors = errors or []


class ManifestError(InvalidInput):
    """The workspace manifest failed validation; `errors` hold one {path, message} per problem."""


class NotAVideoError(InvalidInput):
    """The upload is not a decodable video; the message says what was found instead."""


class StageError(DreamError):
    """A stage could not do its work for a reason that a retry will not change."""


class StageUnavailable(StageError):
    """The DAG needs a stage that is not in the registry (not built yet, or not installed)."""

    def __init__(self, stage: str) -> None:
        super().__init__(f"stage {stage} is not available")
        self.stage = stage


class TransientError(DreamError):
    """A dependency (database, broker, object store) failed; retrying later may succeed."""


class StorageError(DreamError):
    """Base of object-store failures."""


class ObjectNotFound(StorageError):
    """The key does not exist."""


class StoreUnavailable(StorageError, TransientError):
    """The object store could not be reached or refused the request."""
