"""A small host-side text progress bar (no tqdm): carriage-return redraws on a terminal, plain
lines (every ~10% or 30 s) when the stream is a file or a CI log.

It never touches device values: callers pass counts they already have on the host (the training
loop at its logging steps, where it syncs anyway; evaluation through a `jax.debug.callback`).

    bar = Progress(1000, "train")
    bar.update(100, loss=0.31)      # 100 of 1000 done
    bar.close()
    run_datagen(config, progress=Progress(0, "datagen"))   # also a (done, total) callback
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

_BAR_WIDTH = 24
_LINE_FRACTION = 0.1  # non-TTY: a line per 10% of the total ...
_LINE_INTERVAL_S = 30.0  # ... or per 30 s, whichever comes first


class Progress:
    """Progress of `total` units of work, `desc` its label.

    update(n_done, **postfix): n_done is the count done so far (absolute, not an increment);
    postfix values are shown after the bar (floats with 4 significant digits). Calls that would
    move the count backwards (callbacks that arrive out of order) only refresh the postfix.
    Redraws at most every `min_interval_s` on a TTY; the final state is always shown by close().
    `initial`: the count already done when the bar starts (a resumed run), left out of the rate.
    """

    def __init__(self, total: int, desc: str = "", stream: TextIO | None = None,
                 min_interval_s: float = 0.5, *, enabled: bool = True, initial: int = 0):
        if total < 0:
            raise ValueError(f"total must be >= 0, got {total}")
        if min_interval_s < 0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        self.total = int(total)
        self.desc = desc
        self.stream = sys.stderr if stream is None else stream
        self.min_interval_s = min_interval_s
        self.enabled = enabled
        self.n = self._start_n = int(initial)
        self.postfix: dict = {}
        self._tty = _is_tty(self.stream)
        self._start = time.perf_counter()
        self._last_draw = -float("inf")
        self._last_line_n = self.n
        self._last_line_t = self._start
        self._shown_n: int | None = None
        self._updated = False
        self._closed = False

    def __call__(self, done: int, total: int | None = None) -> None:
        """The (done, total) callback form used by `run_datagen` and `make_evaluate`."""
        if total is not None and total != self.total:
            self.total = int(total)
        self.update(done)

    def update(self, n_done: int, **postfix) -> None:
        if self._closed:
            return
        self.n = max(self.n, int(n_done))
        self._updated = True
        if postfix:
            self.postfix = postfix
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._tty:
            if now - self._last_draw >= self.min_interval_s or self._finished():
                self._redraw(now)
        elif self._line_due(now):
            self._print_line(now)

    def close(self) -> None:
        """Shows the final state (and ends the TTY line); later updates are ignored. A bar that
        was never updated (e.g. no dataset had to be generated) prints nothing."""
        if self._closed:
            return
        self._closed = True
        if not self.enabled or not self._updated:
            return
        now = time.perf_counter()
        if self._tty:
            self._redraw(now)
            self.stream.write("\n")
            self.stream.flush()
        elif self._shown_n != self.n:
            self._print_line(now)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- drawing --------------------------------------------------------------------------

    def _finished(self) -> bool:
        return self.total > 0 and self.n >= self.total

    def _line_due(self, now: float) -> bool:
        if self._shown_n == self.n:
            return False
        if self._finished() or now - self._last_line_t >= _LINE_INTERVAL_S:
            return True
        return self.total > 0 and self.n - self._last_line_n >= _LINE_FRACTION * self.total

    def _redraw(self, now: float) -> None:
        self.stream.write("\r" + self.format(now) + "\x1b[K")  # erase what a longer line left
        self.stream.flush()
        self._last_draw = now
        self._shown_n = self.n

    def _print_line(self, now: float) -> None:
        self.stream.write(self.format(now, bar=False) + "\n")
        self.stream.flush()
        self._last_line_n, self._last_line_t, self._shown_n = self.n, now, self.n

    def format(self, now: float | None = None, *, bar: bool = True) -> str:
        """`desc  42%|#####     | 420/1000 [00:10<00:14, 41.2/s] loss=0.3100`."""
        now = time.perf_counter() if now is None else now
        elapsed = now - self._start
        rate = (self.n - self._start_n) / elapsed if elapsed > 0 else 0.0
        parts = [self.desc] if self.desc else []
        if self.total > 0:
            fraction = min(self.n / self.total, 1.0)
            filled = int(round(fraction * _BAR_WIDTH))
            drawn = f"|{'#' * filled}{' ' * (_BAR_WIDTH - filled)}|" if bar else ""
            eta = (self.total - self.n) / rate if rate > 0 else None
            parts.append(f"{100 * fraction:3.0f}%{drawn} {self.n:,}/{self.total:,} "
                         f"[{_clock(elapsed)}<{_clock(eta)}, {rate:.1f}/s]")
        else:
            parts.append(f"{self.n:,} [{_clock(elapsed)}, {rate:.1f}/s]")
        if self.postfix:
            parts.append(" ".join(f"{k}={_short(v)}" for k, v in self.postfix.items()))
        return " ".join(parts)


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


def _clock(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    seconds = int(seconds)
    hours, rest = divmod(seconds, 3600)
    return (f"{hours}:" if hours else "") + f"{rest // 60:02d}:{rest % 60:02d}"


def _short(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)
