"""Result files, written on the host from what the library returns: `sweeps` (grid and
range), `nominal`, `tuning`, and what they share (`common`)."""
