"""A dependency-free progress bar (stderr) with rate and ETA, for long training and dataset runs.

    bar = Progress(total=1_000_000, unit="env steps", desc="pretrain")
    bar.update(n, return_=12.3)   # extra keyword values are shown after the rate
    bar.close()

On a terminal it redraws one line; when stderr is a file (CI logs, `setsid ... > log`) it prints a
line at most every `log_every_s` seconds so logs stay readable.
"""

from __future__ import annotations

import sys
import time


def _fmt_time(s: float) -> str:
    if s != s or s == float("inf"):
        return "?"
    s = int(round(s))
    h, r = divmod(s, 3600)
    m, s = divmod(r, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _fmt_num(x: float) -> str:
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= div:
            return f"{x / div:.2f}{unit}"
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


class Progress:
    def __init__(self, total: float, unit: str = "it", desc: str = "", initial: float = 0,
                 stream=None, log_every_s: float = 10.0, width: int = 24):
        self.total, self.unit, self.desc = float(total), unit, desc
        self.n = float(initial)
        self.start_n = float(initial)
        self.t0 = time.time()
        self.stream = stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.log_every_s, self.width = log_every_s, width
        self._last_print = 0.0
        self.extra: dict[str, object] = {}

    def rate(self) -> float:
        dt = time.time() - self.t0
        return (self.n - self.start_n) / dt if dt > 0 else 0.0

    def line(self) -> str:
        frac = min(self.n / self.total, 1.0) if self.total > 0 else 1.0
        fill = int(frac * self.width)
        bar = "#" * fill + "-" * (self.width - fill)
        r = self.rate()
        eta = max(self.total - self.n, 0) / r if r > 0 else float("inf")  # a last batch may overshoot
        extra = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.extra.items())
        return (f"{self.desc} [{bar}] {frac * 100:5.1f}% {_fmt_num(self.n)}/{_fmt_num(self.total)} "
                f"{_fmt_num(r)} {self.unit}/s elapsed {_fmt_time(time.time() - self.t0)} "
                f"ETA {_fmt_time(eta)} {extra}").rstrip()

    def update(self, n: float = 1, **extra) -> None:
        self.n += n
        self.extra.update(extra)
        now = time.time()
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
        elif now - self._last_print >= self.log_every_s or self.n >= self.total:
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self._last_print = now

    def close(self) -> None:
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K\n")
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()
