"""What every command (the `streamvln-jax` subcommands and the Habitat worker) shares: errors that reach the
user as one line (no traceback), comma-separated values, and the exit codes: 0 done, 1 a check that failed (a
command's own result), 2 a user error (argparse's code for a bad command line), 130 interrupted."""

from __future__ import annotations

import sys
from typing import Callable, List, Optional

USER_ERROR = 2
INTERRUPTED = 130


class UserError(Exception):
    """Bad input from the user (a file, key or field); the message says what to fix."""


def run_command(body: Callable[[], Optional[int]]) -> int:
    """`body()`'s exit code (None: 0); a user error prints `error: <message>` to stderr and returns USER_ERROR,
    Ctrl-C prints `interrupted` and returns INTERRUPTED."""
    try:
        return int(body() or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return INTERRUPTED
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return USER_ERROR


def comma_list(value: Optional[str]) -> Optional[List[str]]:
    """"a,b," -> ["a", "b"] (empty items dropped); None or "" -> None (no filter)."""
    return [v for v in value.split(",") if v] if value else None
