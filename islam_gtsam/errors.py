"""The one exception type for errors a user can cause (bad path, format, config key, input).

Its message is a single line that says what is wrong and what to do; the CLI prints it without
a traceback and exits non-zero. Programming errors keep their ordinary exception types.
The class is defined in `factors.errors` (the lowest layer, which imports nothing of the package)
and is the same class here.
"""

from __future__ import annotations

from factors.errors import IslamError

__all__ = ["IslamError"]
