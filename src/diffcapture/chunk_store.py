"""Chunk files of the batch executor: atomic save, a checked load that names what is
wrong with a damaged file, moving such a file aside, and the fingerprint of the code that
computed a chunk (part of every chunk key, `batch.sweep_key`)."""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path

import numpy as np

from diffcapture.outputs import record_written


# The package's modules that do not change any simulated number (front ends, files,
# figures); every other .py file of the package is hashed into the chunk key.
_NON_NUMERICAL = ("cli", "plots", "reports")


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """Hash of the package version, its numerical source files and the versions of the
    libraries that compute (JAX, jaxlib, MuJoCo): a change to any of them changes every
    chunk key, so a resume never reuses numbers of other code."""
    import importlib.metadata as md

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for dist in ("diffcapture", "jax", "jaxlib", "mujoco", "mujoco-mjx"):
        try:
            h.update(f"{dist}={md.version(dist)};".encode())
        except md.PackageNotFoundError:
            h.update(f"{dist}=?;".encode())
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[0] in _NON_NUMERICAL:
            continue
        h.update(str(rel).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def save_chunk(path: Path, piece: dict[str, np.ndarray]) -> None:
    """Atomic: recorded in the folder's manifest, written beside its final name, then
    renamed over it."""
    record_written(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **piece)
    os.replace(tmp, path)


class DamagedChunk(Exception):
    """A chunk file that cannot be read back as the chunk it should hold."""


def load_chunk(path: Path, n: int, expected: set[str]) -> dict[str, np.ndarray]:
    """The arrays of a chunk file of `n` elements; DamagedChunk if it is truncated, not
    an npz, lacks an array, or holds the wrong number of elements or NaN flags."""
    try:
        with np.load(path, allow_pickle=False) as z:
            piece = {k: z[k] for k in z.files}
    except Exception as err:  # noqa: BLE001 (zip, EOF, pickle, OS errors alike)
        raise DamagedChunk(f"{type(err).__name__}: {err}") from None
    missing = sorted(expected - set(piece))
    if missing:
        raise DamagedChunk(f"no array {missing[0]}")
    bad = [k for k, v in piece.items() if v.ndim == 0 or v.shape[0] != n]
    if bad:
        raise DamagedChunk(f"array {bad[0]} does not hold {n} elements")
    return piece


def move_aside(path: Path) -> Path:
    """Renames a damaged chunk file out of the way (recorded, so --no-resume removes it)."""
    k = 0
    while (aside := path.with_name(f"{path.name}.damaged{k or ''}")).exists():
        k += 1
    record_written(aside)
    os.replace(path, aside)
    return aside
