"""The one executor of batched rollouts: sweeps, tuning references and benchmarks all run
their (gain set, target initial state) batches through `run_batch`.

A batch is cut into equal chunks of at most `max_batch` elements and, with a cache
folder, each chunk's results are written atomically to `DIR/<key>/` as soon as it
finishes. A chunk runs as calls of ONE compiled width (`call_width`), each sharded over
every local device along its batch axis (`jax.make_mesh`, `NamedSharding`), the last call
padded. On the CPU that width is fixed (8 per device), whatever `max_batch` or the batch
size, so an element's numbers are bitwise the same in any chunking, padding or company
(tests/test_reliability.py); on a GPU a chunk is padded to a power-of-two bucket, and
results may differ in the last bits between layouts that give different buckets.

The key hashes everything the numbers depend on (scenario, duration, dtype, the batch's
inputs, the chunk layout, the package version and a hash of its numerical source files,
the JAX, jaxlib and MuJoCo versions), so a run started again with the same arguments loads
the finished chunks and computes only the rest, and gives the same results as an
uninterrupted run; a chunk file that cannot be read is named, moved aside and computed
again. Each element is independent (the rollout
freezes and flags an element that diverges), so one bad gain set changes nothing else in
its chunk. Progress (a line on resume, one before compiling, fractional updates after
each time chunk of the rollout) and time estimates are reported from the host.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.conditions import TargetInitialState, repeated_nominal
from diffcapture.control import Gains
from diffcapture.errors import EmptyRangeError, GridError
from diffcapture.gains_io import gains_batch, scenario_gains
from diffcapture.mjcf import build_model
from diffcapture.chunk_store import (DamagedChunk, code_fingerprint, load_chunk, move_aside,
                                     save_chunk)
from diffcapture.outputs import record_written, remove_written_tree
from diffcapture.physics import Physics
from diffcapture.rollout import Rollout, RolloutResult
from diffcapture.scenario import Scenario
from diffcapture.scenario_io import scenario_to_dict
from diffcapture.signals import ACCUMULATOR_FIELDS

# Elements per chunk when the user gives no --max-batch: a CPU gains nothing from wide
# batches beyond its cores' vector units, a GPU needs thousands to fill (mjx-facts.md).
DEFAULT_MAX_BATCH = {"cpu": 64, "gpu": 8192}

# Elements per compiled call on the CPU (per device): one width for every chunk, so no
# element's arithmetic depends on the batch layout (XLA vectorises differently at
# different widths). 8 fills two AVX2 registers of float64 lanes or one AVX-512.
CPU_CALL_WIDTH = 8

_CHUNK_FORMAT = 2  # bump when the chunk file contents change


@dataclass(frozen=True)
class ChunkLayout:
    """How a batch of `n` elements is cut: `n_chunks` chunks of `size` (last padded)."""

    n: int
    size: int
    n_chunks: int

    @staticmethod
    def plan(n: int, max_batch: int, n_devices: int = 1) -> "ChunkLayout":
        """As few chunks as `max_batch` allows, balanced, each a multiple of n_devices."""
        if n < 1:
            raise EmptyRangeError("a sweep needs at least one element")
        if max_batch < 1:
            raise GridError(f"max_batch = {max_batch}: allowed >= 1")
        n_chunks = -(-n // max_batch)
        size = -(-n // n_chunks)
        size = -(-size // n_devices) * n_devices
        return ChunkLayout(n=n, size=size, n_chunks=-(-n // size))

    def bounds(self, c: int) -> tuple[int, int]:
        return c * self.size, min((c + 1) * self.size, self.n)


def call_width(size: int, n_devices: int, backend: str | None = None) -> int:
    """Elements per compiled call for a chunk of `size` on `n_devices` devices."""
    backend = backend or jax.default_backend()
    if backend == "cpu":
        return CPU_CALL_WIDTH * n_devices
    per_device = -(-size // n_devices)
    return (1 << max(per_device - 1, 0).bit_length()) * n_devices


def default_max_batch() -> int:
    return DEFAULT_MAX_BATCH.get(jax.default_backend(), DEFAULT_MAX_BATCH["gpu"])


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A one-axis mesh ("batch") over the given or every local device."""
    devices = list(devices) if devices is not None else jax.local_devices()
    return jax.make_mesh((len(devices),), ("batch",), devices=devices,
                         axis_types=(jax.sharding.AxisType.Auto,))


@functools.lru_cache(maxsize=4)
def _rollout(scenario: Scenario, duration: float, dtype_name: str,
             devices: tuple, saturation: str = "clip") -> Rollout:
    """One compiled rollout per (scenario, duration, dtype, devices, saturation), shared
    by sweeps, its batch sharded over the devices."""
    return Rollout(build_model(scenario), duration=duration, dtype=jnp.dtype(dtype_name),
                   mesh=batch_mesh(devices), saturation=saturation)


def _digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.ascontiguousarray(np.asarray(leaf, np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def sweep_key(scenario: Scenario, duration: float, dtype_name: str, gains: Gains,
              ics: TargetInitialState, layout: ChunkLayout,
              physics: Physics | None = None, saturation: str = "clip") -> str:
    """Hash of everything a sweep's numbers depend on (not of the devices it runs on)."""
    payload = json.dumps({
        "format": _CHUNK_FORMAT,
        "code": code_fingerprint(),
        "scenario": scenario_to_dict(scenario),
        "duration": duration,
        "dtype": dtype_name,
        "gains": _digest(gains),
        "ics": _digest(ics),
        "physics": None if physics is None else _digest(physics),
        "saturation": saturation,
        "layout": [layout.n, layout.size, layout.n_chunks],
    }, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


_RESULT_ARRAYS = ("diverged", "diverged_at", "final_qpos", "final_qvel")


def _slice_pad(tree, lo: int, hi: int, size: int):
    """Elements lo:hi, padded to `size` by repeating the last one (pads are dropped)."""
    def f(a):
        a = np.asarray(a)[lo:hi]
        if hi - lo < size:
            a = np.concatenate([a, np.repeat(a[-1:], size - (hi - lo), axis=0)])
        return a
    return jax.tree_util.tree_map(f, tree)


@dataclass
class BatchRun:
    """What `run_batch` returns: the merged RolloutResult and how it was obtained."""

    result: RolloutResult
    key: str
    layout: ChunkLayout
    n_devices: int
    computed_chunks: list[int] = field(default_factory=list)
    chunk_wall_s: list[float] = field(default_factory=list)


Progress = Callable[[float, int], None]


class IncompleteSweep(RuntimeError):
    """Raised by a `part` of a sweep once its own chunks are saved but others are not."""

    def __init__(self, missing: list[int], n_chunks: int):
        self.missing = missing
        super().__init__(f"{len(missing)} of {n_chunks} chunks are not finished yet (other "
                         "parts); run again once every part is done to merge")


def run_batch(scenario: Scenario, gains: Gains, ics: TargetInitialState, *,
              physics: Physics | None = None, saturation: str = "clip",
              duration: float | None = None, max_batch: int | None = None,
              cache_dir: str | Path | None = None, progress: Progress | None = None,
              devices: Sequence[jax.Device] | None = None, dtype=None,
              part: tuple[int, int] | None = None) -> BatchRun:
    """Rolls out every (gains[i], ics[i]) pair (numpy-valued, leading batch axis), each
    with its own physics[i] when a Physics batch is given (else the scenario's).
    `saturation`: "clip" (the actuators' physical limit, for verdicts) or "smooth" (the
    tuner's, so that searches and gradient descent score one objective).

    The batch runs in `ChunkLayout.plan(n, max_batch, n_devices)` chunks, each sharded
    over `devices` (default: every local device). With `cache_dir`, each finished chunk is
    saved atomically under cache_dir/<key>/ and reused by a later call with the same
    arguments. `progress(chunks_done, n_chunks)` is called on the host with fractional
    values while a chunk runs and with the whole number once it is saved.

    `part = (i, n)` computes only the chunks c with c % n == i (one of n hosts or jobs
    sharing `cache_dir`), and raises IncompleteSweep if, after that, chunks of other
    parts are still missing.
    """
    duration = float(scenario.simulation.duration if duration is None else duration)
    dtype_name = jnp.dtype(dtype or jnp.result_type(float)).name
    devices = tuple(devices) if devices is not None else tuple(jax.local_devices())
    n_dev = len(devices)
    n = int(np.asarray(ics.vx).shape[0])
    layout = ChunkLayout.plan(n, max_batch or default_max_batch(), n_dev)
    key = sweep_key(scenario, duration, dtype_name, gains, ics, layout, physics, saturation)
    chunk_dir = None
    if cache_dir is not None:
        chunk_dir = Path(cache_dir) / key
        chunk_dir.mkdir(parents=True, exist_ok=True)
        manifest = chunk_dir / "manifest.json"
        if not manifest.exists():
            record_written(manifest)
            tmp = manifest.with_name(f".manifest.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"key": key, "n": n, "chunk_size": layout.size,
                                       "n_chunks": layout.n_chunks, "duration": duration,
                                       "dtype": dtype_name}, indent=1))
            os.replace(tmp, manifest)
    if part is not None:
        i, m = part
        if cache_dir is None or not (m >= 1 and 0 <= i < m):
            raise GridError(f"part {i}/{m}: needs a cache folder and 0 <= i < n")
    width = call_width(layout.size, n_dev)
    rollout = None
    if progress is not None and chunk_dir is not None and hasattr(progress, "resumed"):
        reused = sum((chunk_dir / f"chunk_{c:05d}.npz").exists()
                     for c in range(layout.n_chunks))
        progress.resumed(reused, layout.n_chunks, chunk_dir)
    expected = {f"acc_{k}" for k in ACCUMULATOR_FIELDS} | set(_RESULT_ARRAYS)
    missing: list[int] = []
    pieces: list[dict[str, np.ndarray]] = []
    run = BatchRun(result=None, key=key, layout=layout, n_devices=n_dev)  # type: ignore
    for c in range(layout.n_chunks):
        lo, hi = layout.bounds(c)
        path = chunk_dir / f"chunk_{c:05d}.npz" if chunk_dir is not None else None
        piece = None
        if path is not None and path.exists():
            try:
                piece = load_chunk(path, hi - lo, expected)
            except DamagedChunk as err:
                aside = move_aside(path)
                print(f"diffcapture: chunk {path} cannot be read ({err}); moved to "
                      f"{aside.name} and computing it again", file=sys.stderr, flush=True)
        if piece is not None:
            pieces.append(piece)
        elif part is not None and c % part[1] != part[0]:
            missing.append(c)
            continue
        else:
            if rollout is None:
                if progress is not None and hasattr(progress, "compiling"):
                    progress.compiling(f"the rollout of {layout.size} x {duration:g} s")
                rollout = _rollout(scenario, duration, dtype_name, devices, saturation)
            t0 = time.perf_counter()
            calls = []
            n_calls = -(-(hi - lo) // width)
            for j in range(n_calls):
                a, b = lo + j * width, min(lo + (j + 1) * width, hi)
                inner = None
                if progress is not None:
                    inner = (lambda done, total, c=c, j=j:  # noqa: E731
                             progress(c + 0.999 * (j + done / total) / n_calls,
                                      layout.n_chunks))
                p = None if physics is None else _slice_pad(physics, a, b, width)
                res = rollout(_slice_pad(gains, a, b, width), _slice_pad(ics, a, b, width),
                              progress=inner, physics=p)
                call = {f"acc_{k}": v[:b - a] for k, v in res.accumulators.items()}
                call.update({k: getattr(res, k)[:b - a] for k in _RESULT_ARRAYS})
                calls.append(call)
            piece = {k: np.concatenate([p[k] for p in calls]) for k in calls[0]}
            if path is not None:
                save_chunk(path, piece)
            pieces.append(piece)
            run.computed_chunks.append(c)
            run.chunk_wall_s.append(time.perf_counter() - t0)
        if progress is not None:
            progress(float(c + 1), layout.n_chunks)
    if part is not None:
        missing = [c for c in missing
                   if not (chunk_dir / f"chunk_{c:05d}.npz").exists()]  # done meanwhile
        if missing:
            raise IncompleteSweep(missing, layout.n_chunks)
        full = run_batch(scenario, gains, ics, physics=physics, saturation=saturation,
                         duration=duration,
                         max_batch=max_batch, cache_dir=cache_dir, devices=devices,
                         dtype=dtype)
        full.computed_chunks, full.chunk_wall_s = run.computed_chunks, run.chunk_wall_s
        return full
    merged = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
    run.result = RolloutResult(
        accumulators={k[4:]: v for k, v in merged.items() if k.startswith("acc_")},
        **{k: merged[k] for k in _RESULT_ARRAYS}, duration=duration)
    return run


def estimate_seconds(scenario: Scenario, n_elements: int, duration: float | None = None,
                     max_batch: int | None = None, devices=None, dtype=None,
                     saturation: str = "clip") -> float:
    """Wall time that `run_batch` of `n_elements` rollouts will take here (compilation
    not counted), from one timed time-chunk of the very function the sweep will run, so
    the probe's compilation is not wasted."""
    duration = float(scenario.simulation.duration if duration is None else duration)
    dtype_name = jnp.dtype(dtype or jnp.result_type(float)).name
    devices = tuple(devices) if devices is not None else tuple(jax.local_devices())
    layout = ChunkLayout.plan(n_elements, max_batch or default_max_batch(), len(devices))
    width = call_width(layout.size, len(devices))
    rollout = _rollout(scenario, duration, dtype_name, devices, saturation)
    g = gains_batch([scenario_gains(scenario)] * width, scenario.arms.n_arms)
    x = repeated_nominal(scenario, width)
    per_step = rollout.seconds_per_step(g, x)
    return per_step * rollout.total_steps * layout.n_chunks * -(-layout.size // width)


def remove_chunk_cache(cache_dir: str | Path) -> list[Path]:
    """Removes the chunk files the tool wrote under `cache_dir` (--no-resume); returns
    the files it kept because the tool did not write them."""
    return remove_written_tree(cache_dir)
