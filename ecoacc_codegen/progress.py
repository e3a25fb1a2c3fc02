"""Progress of long loops: a tqdm bar on a terminal, plain log lines anywhere else.

On a terminal (``file``, stderr by default, is a tty) the bar redraws itself in place, as
tqdm draws it. In a log file, a pipe or CI each redraw would be one more carriage-return
line, so there the progress goes to this package's log at INFO instead: a line each time
another tenth of the total is done and one when the loop ends early, each with what runs,
done/total, the time elapsed (and left) and the bar's postfix (the residual, the task).
The CLI prints INFO lines on stdout; ``-q`` leaves them out like any other progress line.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TextIO

from tqdm import tqdm

_log = logging.getLogger(__name__)

#: Off a terminal: one log line per this share of the total.
LOG_EVERY_SHARE = 0.1


def progress_bar(
    iterable: Iterable[Any] | None = None,
    *,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool = False,
    leave: bool = False,
    bar_format: str | None = None,
    file: TextIO | None = None,
) -> Any:
    """A tqdm bar on ``file`` when it is a terminal, else a :class:`LogProgress` (the same
    calls: iteration, ``update``, ``set_postfix``, ``set_postfix_str``, ``close``, ``n``)."""
    stream = file if file is not None else sys.stderr
    if disable or is_terminal(stream):
        return tqdm(
            iterable,
            total=total,
            desc=desc,
            unit=unit,
            disable=disable,
            leave=leave,
            bar_format=bar_format,
            file=stream,
        )
    return LogProgress(iterable, total=total, desc=desc, unit=unit)


def is_terminal(stream: Any) -> bool:
    """Whether ``stream`` is an open terminal."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


class LogProgress:
    """A progress bar as log lines: one per :data:`LOG_EVERY_SHARE` of ``total`` (the
    whole, without a total) and, on ``close``, one for what was done since the last."""

    def __init__(
        self, iterable: Iterable[Any] | None = None, *, total: int | None, desc: str, unit: str
    ) -> None:
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.n = 0
        self.postfix = ""
        self._started_s = time.monotonic()
        self._logged_n = 0
        self._logged_tenth = 0
        self._closed = False

    def __iter__(self) -> Iterator[Any]:
        assert self.iterable is not None, "LogProgress without an iterable"
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LogProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.total:
            tenth = int(self.n / self.total / LOG_EVERY_SHARE + 1e-9)
            if tenth > self._logged_tenth:
                self._logged_tenth = tenth
                self._emit()

    def set_postfix(
        self, ordered_dict: dict[str, Any] | None = None, refresh: bool = True, **kwargs: Any
    ) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = str(s)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self.n != self._logged_n or not self.total:
                self._emit()

    def line(self) -> str:
        """``desc: done/total unit (share), elapsed[, left][, postfix]``."""
        elapsed_s = time.monotonic() - self._started_s
        if self.total:
            share = min(self.n / self.total, 1.0)
            if self.unit == "%":
                done = f"{100 * share:.0f} %"
            else:
                done = f"{self.n}/{self.total} {self._units()} ({100 * share:.0f} %)"
        else:
            share, done = 0.0, f"{self.n} {self._units()}"
        parts = [f"{done}, {tqdm.format_interval(elapsed_s)} elapsed"]
        if 0 < share < 1:
            parts.append(f"about {tqdm.format_interval(elapsed_s * (1 - share) / share)} left")
        if self.postfix:
            parts.append(self.postfix)
        return f"{self.desc}: {', '.join(parts)}" if self.desc else ", ".join(parts)

    def _units(self) -> str:
        count = self.total or self.n
        return self.unit if count == 1 or self.unit.endswith("s") else f"{self.unit}s"

    def _emit(self) -> None:
        self._logged_n = self.n
        _log.info(self.line())
