"""Host-side progress bars on stderr, drawn by tqdm.

`Progress` adapts tqdm to how this library reports progress: callers pass the absolute count
done so far (the training loop at its logging steps, where it syncs with the device anyway;
evaluation and data generation through a `(done, total)` callback), never device values. On a
terminal the bar redraws in place; in a log file (not a TTY) each redraw is a plain line, at
most one per `log_interval_s`.

    bar = Progress(1000, "train")
    bar.update(100, loss=0.31)      # 100 of 1000 done
    bar.close()
    run_datagen(config, progress=Progress(0, "datagen"))   # also a (done, total) callback
"""

from __future__ import annotations

import sys
from typing import TextIO

from tqdm import tqdm


class Progress:
    """Progress of `total` units of work (0: not known yet), `desc` its label.

    update(n_done, **postfix): n_done is the count done so far (absolute, not an increment);
    postfix values are shown after the bar. Calls that would move the count backwards
    (callbacks arriving out of order) only refresh the postfix. A TTY redraws at most every
    `min_interval_s`, a log file every `log_interval_s`; close() always shows the final state.
    `initial`: the count already done when the bar starts (a resumed run), left out of the rate.
    enabled=False (the CLI's --noprogress) prints nothing.
    """

    def __init__(self, total: int, desc: str = "", stream: TextIO | None = None,
                 min_interval_s: float = 0.5, *, enabled: bool = True, initial: int = 0,
                 log_interval_s: float = 30.0):
        if total < 0:
            raise ValueError(f"total must be >= 0, got {total}")
        if min_interval_s < 0 or log_interval_s < 0:
            raise ValueError(f"min_interval_s and log_interval_s must be >= 0, got "
                             f"{min_interval_s}, {log_interval_s}")
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.desc = desc
        self.n = int(initial)
        self.total = int(total)
        tty = _is_tty(self.stream)
        self._bar: tqdm | None = None
        self._options = dict(
            desc=desc or None, initial=self.n, file=self.stream if tty else _Lines(self.stream),
            mininterval=min_interval_s if tty else log_interval_s, miniters=1,
            dynamic_ncols=tty, ncols=None if tty else 100, ascii=not tty, leave=True)

    def __call__(self, done: int, total: int | None = None) -> None:
        """The (done, total) callback form used by `run_datagen` and `make_evaluate`."""
        if total is not None and total != self.total:
            self.total = int(total)
            if self._bar is not None:
                self._bar.total = self.total
        self.update(done)

    def update(self, n_done: int, **postfix) -> None:
        if not self.enabled or self._closed:
            return
        if self._bar is None:  # opened at the first update: an unused bar prints nothing
            self._bar = tqdm(total=self.total or None, **self._options)
        n_done = int(n_done)
        if postfix:
            self._bar.set_postfix({k: _short(v) for k, v in postfix.items()}, refresh=False)
        if n_done > self.n:
            self._bar.update(n_done - self.n)
            self.n = n_done
        elif postfix:
            self._bar.refresh()

    _closed = False

    def close(self) -> None:
        """Shows the final state; later updates are ignored."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Lines:
    """A file for tqdm that turns its carriage-return redraws into plain lines (log files)."""

    def __init__(self, stream: TextIO):
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip()
        if line:
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


def _short(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)
