"""Searches at equal wall time: best objective so far against wall time, every method of
every search space on one axis."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the non-interactive backend)
import numpy as np  # noqa: E402

_MARKERS = {"random search": "s", "CMA-ES": "^", "gradient": "o", "hybrid": "D"}
# Repeats of one space and method (several seeds) share its colour, each a shade darker
# or lighter, and alternate filled and open markers, so that their lines stay apart.
_REPEAT_FILL = ("full", "none")


def _shade(colour, k: int, n: int):
    """The k-th of n shades of `colour`: from 35 % darker (k = 0) to 35 % lighter
    (k = n - 1), the colour itself when n is 1."""
    rgb = np.asarray(matplotlib.colors.to_rgb(colour))
    f = 0.0 if n == 1 else -0.35 + 0.7 * k / (n - 1)
    return tuple(rgb * (1 + f) if f < 0 else rgb + (1 - rgb) * f)


def _runs(entries: list[dict]) -> Counter:
    """How many entries each (space, method) has: more than one means repeats (seeds)."""
    return Counter((e["space"], e["method"]) for e in entries)


def entry_labels(entries: list[dict]) -> list[str]:
    """The label of each search entry (a dict with "space", "method" and "seed"):
    "space: method", with ", seed S" where that space and method occur more than once.
    One rule for the figure's lines, the Monte-Carlo names and the summary lines of
    `benchmarks/robust_tuning.py`, so that they always agree."""
    runs = _runs(entries)
    return [f"{e['space']}: {e['method']}"
            + (f", seed {e['seed']}" if runs[e["space"], e["method"]] > 1 else "")
            for e in entries]


def plot_search_traces(methods: list[dict], path: str | Path, budget_s: float | None = None,
                       title: str = "Robust tuning at equal wall time",
                       ylabel: str = "best objective so far (CVaR of J + penalty)",
                       log: bool = True) -> None:
    """One line per entry of `methods` (each with "space", "method" and a "trace" of
    wall_s and best lists): the best objective so far against wall time after
    compilation; colour and marker = method, line style = search space; the budget as a
    vertical line; a log axis unless `log` is False. Where a space and method ran more
    than once (with several seeds), each line's label gives its "seed", and the repeats
    take successive shades of the method's colour with filled and open markers in turn."""
    fig, ax = plt.subplots(figsize=(8, 5))
    spaces = sorted({m["space"] for m in methods})
    styles = dict(zip(spaces, ("-", "--", ":", "-.")))
    names = sorted({m["method"] for m in methods})
    colours = dict(zip(names, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    runs = _runs(methods)  # the repeats that entry_labels names by seed
    seen: Counter = Counter()
    for m, label in zip(methods, entry_labels(methods)):
        run = (m["space"], m["method"])
        k = seen[run]
        seen[run] += 1
        t, y = np.asarray(m["trace"]["wall_s"], float), np.asarray(m["trace"]["best"], float)
        ok = np.isfinite(y) & (np.abs(y) < 1e30)
        if not ok.any():
            continue
        ax.step(t[ok], y[ok], where="post", color=_shade(colours[m["method"]], k, runs[run]),
                ls=styles[m["space"]], marker=_MARKERS.get(m["method"], "."),
                fillstyle=_REPEAT_FILL[k % len(_REPEAT_FILL)], ms=4, lw=1.3, label=label)
    if budget_s is not None:
        ax.axvline(budget_s, color="k", ls=":", lw=1, label="budget")
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("wall time after compilation (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
