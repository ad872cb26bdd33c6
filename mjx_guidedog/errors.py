"""The project's exception type and the CLI convention for user-input errors.

Every file or flag a user supplies is validated where it is read; a problem raises
`GuidedogInputError` whose message names the file (or flag) and what is wrong, in one line.
`cli_main` turns it into that one line on stderr and exit code 2 (argparse's convention for usage
errors), so a shell script can tell bad input (2) from a crash (1).
"""

from __future__ import annotations

import functools
import os
import sys
from typing import Callable


class GuidedogInputError(ValueError):
    """Bad user input: a malformed file, an unknown flag value, an incompatible checkpoint."""

    def __init__(self, source: str | os.PathLike | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}" if self.source else problem)


def cli_main(fn: Callable[..., int | None]) -> Callable[..., int]:
    """Decorator for `main(argv)` functions: input errors become one line and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs) -> int:
        try:
            rc = fn(*args, **kwargs)
        except GuidedogInputError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0 if rc is None else int(rc)

    return wrapper
