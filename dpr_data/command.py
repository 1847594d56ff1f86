"""The one wrapper both commands (`dpr-data`, `dpr-train`) run under: tyro parses the subcommand's dataclass, the
subcommand runs, and what a user can cause comes out as one line `PROG: error: ...` with exit 1, a Ctrl-C as one
line with exit 130, never a traceback.

    sys.exit(cli_main("dpr-data", Command, run, errors=(DprDataError,), interrupted="rerun the same command to resume"))
"""

from __future__ import annotations

import logging
import re
import sys
from collections.abc import Callable, Sequence


def error_line(prog: str, msg: str) -> None:
    print(f"{prog}: error: {msg}", file=sys.stderr)


WORKER_TRACEBACK = re.compile(r"^Caught \w+ in DataLoader worker process \d+\.\nOriginal Traceback[^\n]*\n"
                              r"(?:[ \t][^\n]*\n)*(?:[\w.]+: )?(?P<message>.*)\Z", re.S)


def message(e: BaseException) -> str:
    """What `e` says: for an error raised in a DataLoader worker (torch re-raises it in the main process with the
    worker's traceback as its text), the worker's own message."""
    text = str(e)
    m = WORKER_TRACEBACK.match(text)
    return m.group("message").strip() if m else text


def cli_main(prog: str, command: object, run: Callable[[object], int], *, argv: Sequence[str] | None = None,
             errors: tuple[type[BaseException], ...], interrupted: str) -> int:
    """Parse `argv` as one of `command`'s subcommands and run it; the exit code (see the module doc)."""
    import tyro

    logging.basicConfig(level=logging.WARNING, format=f"{prog}: %(message)s")
    try:
        return run(tyro.cli(command, prog=prog, args=argv))
    except errors as e:
        error_line(prog, message(e))
        return 1
    except KeyboardInterrupt:
        error_line(prog, f"interrupted; {interrupted}")
        return 130
