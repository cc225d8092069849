"""User-facing errors: one line naming the problem and what to do."""


class SixdError(ValueError):
    """A user mistake or unusable input; the CLI prints it as one line and exits non-zero."""
