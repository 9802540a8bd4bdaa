"""The project's one exception type for errors a user can cause (bad path, format, config key, input).

It lives here, in the lowest layer, so that `factors/` depends on gtsam and numpy only;
`islam_gtsam.errors.IslamError` is this same class. Its message is a single line that says what is
wrong and what to do; the CLI prints it without a traceback and exits non-zero. Programming errors
keep their ordinary exception types.
"""

from __future__ import annotations


class IslamError(Exception):
    """A user-facing error with a one-line, actionable message."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
