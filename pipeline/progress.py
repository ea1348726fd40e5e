"""Progress bars that suit where they are printed: a live tqdm bar on a terminal, one plain
line at most every `LOG_INTERVAL_S` seconds in a log or pipe (a bar's carriage-return updates
would otherwise pile up into one huge line)."""

from __future__ import annotations

import contextlib
import sys

from tqdm import tqdm

LOG_INTERVAL_S = 30.0  # off a terminal: a progress line at most this often (and at the end)


class _Lines:
    """A text stream that turns tqdm's `\\r`-refreshed bar into newline-ended lines."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, s: str) -> int:
        text = s.replace("\r", "").strip("\n")
        if text.strip():
            self._stream.write(text + "\n")
        return len(s)

    def flush(self) -> None:
        self._stream.flush()


class _LogBar(tqdm):
    """A bar in a log: `set_postfix` updates the text without printing a line (tqdm's
    default refreshes, bypassing `mininterval`: a line per training step)."""

    def set_postfix(self, ordered_dict=None, refresh=False, **kwargs):
        super().set_postfix(ordered_dict, refresh=refresh, **kwargs)


def progress_bar(*, total: int | None, desc: str, unit: str, disable: bool = False,
                 initial: int = 0, stream=None) -> tqdm:
    """A tqdm bar on `stream` (default stderr): live and as wide as the terminal on a TTY;
    elsewhere a line per `LOG_INTERVAL_S`; nothing when `disable`."""
    stream = sys.stderr if stream is None else stream
    if disable:
        return tqdm(total=total, disable=True)
    if getattr(stream, "isatty", lambda: False)():
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=stream,
                    dynamic_ncols=True)
    return _LogBar(total=total, initial=initial, desc=desc, unit=unit, file=_Lines(stream),
                   mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S, ncols=100,
                   ascii=True)


def close_open_bars() -> None:
    """End every open bar's line (an error message then starts on a line of its own)."""
    for bar in list(getattr(tqdm, "_instances", ())):
        with contextlib.suppress(Exception):  # a bar that cannot redraw must not hide the error
            bar.close()
