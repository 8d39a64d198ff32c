"""Figures, drawn on the host from results the library returns: one matplotlib style
(`style`), the capture's time histories and scene (`timeseries`, `scene`, `capture`),
applicability maps (`maps`) and tuning histories (`tuning`). Nothing in the library
imports this package; the command line and the experiments do."""
