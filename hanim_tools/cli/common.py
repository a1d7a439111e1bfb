"""What every console script shares: option groups, logging, error handling, signals, progress."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Callable

from hanim_tools import __version__, files
from hanim_tools.cli.progress import LineHandler, Progress
from hanim_tools.errors import HanimError

__all__ = ["seconds", "EXIT_OK", "EXIT_USAGE", "run_command", "setup_logging", "add_common", "Progress",
           "verbosity"]

EXIT_OK, EXIT_USAGE = 0, 2


def add_common(p: argparse.ArgumentParser) -> None:
    """-v/--verbose, -q/--quiet and --version."""
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")


def verbosity(args, base: int = 0) -> int:
    return -1 if getattr(args, "quiet", False) else args.verbose + base


BATCH = ("hanim-rebase", "hanim-export", "hanim-calibrate")  # Ctrl-C leaves their work undone: exit 130


def run_command(prog: str, body: Callable[[], int], *extra_errors: type[BaseException],
                interrupted: int | None = None) -> int:
    """Run a console script's body: a user error is one line on stderr and exit status 2. Ctrl-C is
    ``interrupted`` (default 130 for the commands that make a file, whose atomic writes leave nothing
    behind, and 0 for the services, which it stops as they should)."""
    code = interrupted if interrupted is not None else 130 if prog in BATCH else EXIT_OK
    _catch_sigint(makes_files=code == 130)
    try:
        result = body()
        # a Ctrl-C that Python swallowed (files.cancel_writes) still ends the command as interrupted
        return code if files.writes_cancelled() else result
    except (HanimError, *extra_errors) as exc:
        text = getattr(exc, "strerror", None) if isinstance(exc, OSError) else None
        print(f"{prog}: error: {text or exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return code


def _on_sigint(signum, frame) -> None:
    files.cancel_writes()
    raise KeyboardInterrupt


def _catch_sigint(makes_files: bool) -> None:
    """Ctrl-C stops the command, even where the parent ignored SIGINT (a shell script's background job
    inherits SIG_IGN, and Python then never raised KeyboardInterrupt: hanim-sim ran on to its end and wrote
    its file). A command that makes a file gets a handler of its own, which also holds back every file not
    yet written (:func:`hanim_tools.files.cancel_writes`: an interrupt Python swallows in an import leaves no
    file); a service gets Python's own back, so that asyncio.run's graceful Ctrl-C stays its."""
    if threading.current_thread() is not threading.main_thread():
        return
    if makes_files:
        signal.signal(signal.SIGINT, _on_sigint)
    elif signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def setup_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * verbosity
    name = Path(sys.argv[0]).name or "hanim"
    handler = LineHandler(sys.stderr)  # records on their own lines, above a progress line
    handler.setFormatter(logging.Formatter(f"{name}: %(levelname)s: %(message)s"))
    logging.basicConfig(level=max(level, logging.DEBUG), handlers=[handler])
    # websockets' "connection open" and "HTTP response sent" for every page: 88 of hanim-demo's 112 lines on
    # stderr once a browser connected; its warnings and errors still show, its chatter with -vv
    logging.getLogger("websockets").setLevel(logging.DEBUG if verbosity >= 2 else logging.WARNING)


def add_body(p: argparse.ArgumentParser, whose: str) -> None:
    """``--height`` and ``--body``: a performer's proportions (motion.proportions.BodyDescription)."""
    p.add_argument("--height", type=float, metavar="M",
                   help=f"{whose} height in metres (segment lengths from it by Andy's ratios; default 1.75)")
    p.add_argument("--body", metavar="FILE.json",
                   help=f"{whose} body description: height and segment lengths (hanim-calibrate --body-out writes one)")


def body_of(args):
    """The body description ``--height`` and ``--body`` give (None when neither)."""
    return files.read_body(args.body, args.height)


def _number(text: str, kind, low: float, low_ok: bool, high: float = float("inf")):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value >= low if low_ok else value > low) or not value <= high or value != value:
        bound = f"{'at least' if low_ok else 'more than'} {low:g}" + (f" and at most {high:g}" if high != float("inf") else "")
        raise argparse.ArgumentTypeError(f"{text} is out of range: it must be {bound}")
    return value


def seconds(text: str) -> float:
    """argparse type: a time into a recording, in seconds: 0 or more, finite (nan, inf and 1e308 were
    tracebacks)."""
    return _number(text, float, 0.0, True, 1e7)


def positive(text: str) -> float:
    """argparse type: a number above 0 (a rate, a duration)."""
    return _number(text, float, 0.0, False)


def nonnegative(text: str) -> float:
    """argparse type: a number of 0 or more (a tolerance, a delay; 0 may mean none or as fast as possible)."""
    return _number(text, float, 0.0, True)


def rate_hz(text: str) -> float:
    """argparse type: a sample rate in Hz, 1 to 1000 (what frames and recordings carry)."""
    return _number(text, float, 1.0, True, 1000.0)


def count(text: str) -> int:
    """argparse type: a whole number of 1 or more."""
    return _number(text, int, 1, True)
