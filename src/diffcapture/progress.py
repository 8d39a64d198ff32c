"""Progress a user can trust, on stderr: a bar (or, without a terminal, a line every few
seconds) with elapsed time and an ETA from the measured rate, a line before compiling
with the measured compile time it expects, and a line saying how many chunks a resumed
run reused. The host side of `batch.run_batch`'s `progress` callback."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import jax


# Measured compile times of the rollout a job runs before its first progress update, by
# backend: the figure the "compiling ..." line quotes (compiling depends little on the
# batch size; JAX's persistent cache, where one is set, skips most of it).
COMPILE_SECONDS = {
    ("cpu", "sweep"): (25.3, "a 2-core CPU, batch 64, "
                             "benchmarks/results/cli_latency-cpu-2026-12-16.json"),
    ("cpu", "nominal"): (12.6, "a 2-core CPU, "
                               "benchmarks/results/cli_latency-cpu-2026-12-16.json"),
    ("gpu", "sweep"): (11.6, "an H200, benchmarks/results/sweep_speed-NVIDIA-H200-2026-12-13.json"),
}


def compile_estimate(backend: str | None = None,
                     job: str = "sweep") -> tuple[float | None, str]:
    """(seconds, where the figure comes from) for compiling the rollout of a job
    ("sweep" or "nominal") on a backend (default: JAX's)."""
    backend = backend or jax.default_backend()
    return COMPILE_SECONDS.get((backend, job), (None, "not measured on this backend"))


class ProgressBar:
    """Progress with elapsed time and ETA, on stderr.

    `__call__(done, total)` takes the units done (chunks of a sweep, or with `chunked =
    False` any measure such as simulated seconds). A terminal gets one bar redrawn in
    place; any other stream (a log file, a pipe) a line at most every `every_s` seconds
    and the final one. The ETA is the remaining units over the rate measured between
    updates of this run, so neither compilation (before the first update) nor chunks
    loaded from an earlier run (a whole number with no fractional update before it)
    distort it; until two updates have been seen it reads "?".
    `resumed` and `compiling` print one line each, before the work starts.
    """

    def __init__(self, label: str, stream=None, width: int = 30, *, every_s: float = 5.0,
                 unit: str = "chunks", chunked: bool = True, clock=time.perf_counter):
        self.label = label
        self.stream = stream or sys.stderr
        self.width = width
        self.every_s = every_s
        self.unit = unit
        self.chunked = chunked
        self._clock = clock
        self._t0 = clock()
        self._loaded = 0.0
        self._prev_whole = 0.0
        self._saw_fraction = False
        self._first: tuple[float, float] | None = None  # (time, computed) at 1st update
        self._last_print = -math.inf
        self._tty = getattr(self.stream, "isatty", lambda: False)()

    def _line(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()

    def resumed(self, reused: int, total: int, where: str | Path | None = None) -> None:
        """Says how many chunks an earlier run left finished (and will be reused)."""
        if reused:
            self._line(f"{self.label}: resuming: {reused} of {total} chunks reused from an "
                       f"earlier run{f' ({where})' if where else ''}; computing the other "
                       f"{total - reused}")

    def compiling(self, what: str = "the rollout", backend: str | None = None,
                  job: str = "sweep") -> None:
        seconds, source = compile_estimate(backend, job)
        about = (f"about {seconds:.0f} s on a first run, measured on {source}"
                 if seconds is not None else source)
        self._line(f"{self.label}: compiling {what} ({about}; a warm compilation cache "
                   "is faster) ...")

    def __call__(self, done: float, total: float) -> None:
        now = self._clock()
        whole = float(done).is_integer()
        loaded = False
        if self.chunked and whole:
            if not self._saw_fraction:
                self._loaded += done - self._prev_whole
                loaded = True  # the resume line said so already
            self._prev_whole, self._saw_fraction = done, False
        else:
            self._saw_fraction = True
        computed = done - self._loaded
        remaining = total - done
        if computed > 0 and self._first is None:
            self._first = (now, computed)
        final = remaining <= 0
        if not final and not self._tty and (loaded or now - self._last_print < self.every_s):
            return
        self._last_print = now
        eta = "0:00:00" if final else "?"
        if not final and self._first is not None and computed > self._first[1]:
            rate = (computed - self._first[1]) / max(now - self._first[0], 1e-9)
            eta = _hms(remaining / rate)
        fill = int(round(done / total * self.width)) if total else self.width
        fill = min(max(fill, 0), self.width)
        value = f"{done:.1f}/{total:g} {self.unit}"
        if self._tty:
            line = (f"\r{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {value}  "
                    f"elapsed {_hms(now - self._t0)}  ETA {eta}")
            self.stream.write(line + ("\n" if final else ""))
            self.stream.flush()
        else:
            self._line(f"{self.label}: {value}, elapsed {_hms(now - self._t0)}, ETA {eta}")


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
