"""One progress line on a terminal: the stage, how far into it, and the time so far.

Shown only when stderr is a terminal and the command is not ``-q``; piped, it writes nothing. The
line is redrawn twice a second while a stage works (so a long write still shows its clock), and a log
record printed meanwhile goes on its own line above it: :class:`LineHandler`, which
``setup_logging`` installs, clears the line, writes the record and draws the line again.
"""

from __future__ import annotations

import logging
import sys
import threading
import time

__all__ = ["LineHandler", "Progress"]

_WIDTH = 24


class Progress:
    """Stages (``step``) and, within one, a fraction (``update``); ``close`` clears the line."""

    active: Progress | None = None  # the line on the terminal now, for LineHandler

    def __init__(self, stages: list[str], enabled: bool, *, stream=None, tick: float = 0.5) -> None:
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = bool(enabled and isatty is not None and isatty())
        self.stages = list(stages)
        self.done = 0  # stages finished
        self.stage = ""
        self.fraction: float | None = None
        self.start = time.perf_counter()
        self.lock = threading.RLock()
        self._shown = ""
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        if self.enabled:
            Progress.active = self
            self._ticker = threading.Thread(target=self._tick, args=(tick,), daemon=True, name="progress")
            self._ticker.start()

    def step(self, stage: str) -> None:
        """The next stage begins (the ones before it are done)."""
        if not self.enabled:
            return
        with self.lock:
            if self.stage:
                self.done = min(self.done + 1, len(self.stages))
            self.stage, self.fraction = stage, None
            self._draw()

    def update(self, done: float, total: float) -> None:
        """How far the stage is: ``done`` of ``total`` (drawn when the percentage changes)."""
        if not self.enabled or total <= 0:
            return
        with self.lock:
            before = None if self.fraction is None else int(100 * self.fraction)
            self.fraction = min(max(done / total, 0.0), 1.0)
            if int(100 * self.fraction) != before:
                self._draw()

    def line(self) -> str:
        n = max(len(self.stages), 1)
        part = self.fraction or 0.0
        filled = int(_WIDTH * min((self.done + part) / n, 1.0))
        pct = f" {100 * self.fraction:3.0f}%" if self.fraction is not None else ""
        elapsed = time.perf_counter() - self.start
        return (f"[{'#' * filled}{'-' * (_WIDTH - filled)}] {min(self.done + 1, n)}/{n} "
                f"{self.stage:<10}{pct} {elapsed:5.1f}s")

    def _draw(self) -> None:
        text = self.line()
        pad = " " * max(len(self._shown) - len(text), 0)
        self._write("\r" + text + pad)
        self._shown = text

    def clear(self) -> None:
        """Take the line off the terminal (a log record is about to be written)."""
        if self._shown:
            self._write("\r" + " " * len(self._shown) + "\r")
            self._shown = ""

    def redraw(self) -> None:
        if self.stage:
            self._draw()

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # the terminal went away: the work goes on without its line
            self.enabled = False

    def _tick(self, every: float) -> None:
        while not self._stop.wait(every):
            with self.lock:
                if self.enabled and self.stage:
                    self._draw()

    def close(self) -> None:
        if not self.enabled:
            return
        self._stop.set()
        if self._ticker is not None and self._ticker is not threading.current_thread():
            self._ticker.join(timeout=1.0)
        with self.lock:
            self.clear()
            if Progress.active is self:
                Progress.active = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LineHandler(logging.StreamHandler):
    """A stderr handler that keeps log records off the progress line: each goes on its own line."""

    def emit(self, record: logging.LogRecord) -> None:
        bar = Progress.active
        if bar is None or bar.stream is not self.stream:
            super().emit(record)
            return
        with bar.lock:
            bar.clear()
            super().emit(record)
            bar.redraw()
