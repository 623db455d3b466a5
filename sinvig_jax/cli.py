"""One error style for every `python -m sinvig_jax.*` entry point.

    def main(argv=None) -> int:
        args = build_parser().parse_args(argv)
        return cli.run(lambda: _main(args), prog="polish", debug=args.debug)

A failure the user can act on (a missing file, a bad setting, a corrupt input) is printed as one line,
`error: <what> (<which file or key>)`, and the process exits with 2; `--debug` re-raises it with its
traceback. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

EXIT_USAGE = 2


class UserError(ValueError):
    """An input or setting the user can fix; its message names the file or key."""


# The exception types that mean "bad input or settings", not "bug".
USER_ERRORS: tuple[type[BaseException], ...] = (UserError, ValueError, FileNotFoundError, NotADirectoryError,
                                                IsADirectoryError, PermissionError, KeyError)


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")


def format_error(e: BaseException) -> str:
    msg = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
    return f"error: {msg or type(e).__name__}"


def run(fn: Callable[[], int | None], *, debug: bool = False,
        user_errors: tuple[type[BaseException], ...] = USER_ERRORS) -> int:
    """Calls `fn`; a user error becomes one `error: ...` line on stderr and exit code 2."""
    try:
        rc = fn()
    except user_errors as e:
        if debug:
            raise
        print(format_error(e), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0 if rc is None else int(rc)
