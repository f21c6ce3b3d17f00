"""How every command reports a user's mistake: one line ``error: <message>`` on stderr and exit code 2.

The project validates its inputs where it reads them and raises ``ValueError`` or an ``OSError`` (file not found,
a file where a folder belongs, ...) with a message that names the file, field or argument. A traceback adds
nothing for the user who typed the command, so ``run_command`` prints that message on one line instead. With
``--debug`` on the command line or ``EPOS_DEBUG=1`` in the environment the error propagates with its traceback.
Other exceptions (bugs) always show their traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, KeyError, argparse.ArgumentError)
MAX_MESSAGE = 600


def debug_requested(argv: list[str]) -> tuple[bool, list[str]]:
    """(whether the traceback was asked for, ``argv`` without ``--debug``)."""
    env = os.environ.get("EPOS_DEBUG", "").strip().lower() not in ("", "0", "false", "no")
    return env or "--debug" in argv, [a for a in argv if a != "--debug"]


def one_line(error: BaseException) -> str:
    """The error's message on one line (whitespace collapsed, at most ``MAX_MESSAGE`` characters)."""
    message = error.args[0] if isinstance(error, KeyError) and error.args else error
    if isinstance(error, OSError) and error.filename is not None and str(error.filename) not in str(error):
        message = f"{error.filename}: {error.strerror or error}"
    text = " ".join(str(message).split()) or type(error).__name__
    return text if len(text) <= MAX_MESSAGE else text[: MAX_MESSAGE - 3] + "..."


def run_command(main: Callable[[list[str]], int | None], argv: list[str] | None = None) -> int:
    """Run ``main(argv)`` (default ``sys.argv[1:]``) and return its exit code; a user's mistake -> one line, 2."""
    debug, argv = debug_requested(list(sys.argv[1:] if argv is None else argv))
    try:
        code = main(argv)
    except USER_ERRORS as e:
        if debug:
            raise
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    return 0 if code is None else int(code)
