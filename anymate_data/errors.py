"""Exceptions with a meaning the pipeline acts on.

`UserError` ends a command with one line and exit code 2. `AssetDropped` / `AssetFailed` end one asset
with a reason code; the stage records them and goes on with the next asset.
"""


class UserError(Exception):
    """Bad options, an unusable run directory, a missing input: the command cannot run."""


class AssetOutcome(Exception):
    """An asset ends here with a reason code (snake_case, optionally `code:detail`) and a message."""

    status = "failed"

    def __init__(self, reason: str, message: str = ""):
        super().__init__(f"{reason}: {message}" if message else reason)
        self.reason = reason
        self.message = message


class AssetDropped(AssetOutcome):
    """The asset is valid input but does not belong in the dataset (too few bones, no skin, ...)."""

    status = "dropped"


class AssetFailed(AssetOutcome):
    """The asset could not be processed (import error, timeout, crash, rejected URI, ...)."""

    status = "failed"


def missing_extra(package: str, extra: str) -> UserError:
    """The error for an optional dependency that is not installed, naming what to install."""
    return UserError(f"this command needs '{package}': pip install 'anymate-data[{extra}]'")
