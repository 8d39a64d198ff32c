"""What the commands share: the scenario options, the batch options of the sweeps, where
the grid's best set is found, and small parsers. Nothing heavy is imported at module
level (see the package docstring)."""

from __future__ import annotations

import argparse
from pathlib import Path

from diffcapture.errors import GridError, ScenarioError

# Where `grid` writes by default and where `range`, `nominal` and `tune` look for its best
# set when no gains file is given.
DEFAULT_GRID_DIR = Path("runs") / "grid"
DEFAULT_RANGE_DIR = Path("runs") / "range"
GRID_BEST = DEFAULT_GRID_DIR / "best.toml"


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """--scenario FILE and --set section.key=value, shared by every job."""
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML file, e.g. one written by `diffcapture scenario --write` "
                        "(default: the built-in scenario, the paper's system)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   dest="overrides", help="override one scenario value, in the unit its key names (SI unless "
                        "the key ends in _deg, _cm_s or _deg_s), e.g. target.mass=3000; "
                        "applied after --scenario, repeatable (default: none)")


def scenario_from_args(args):
    """The scenario of --scenario (or the defaults) with every --set applied in order."""
    from diffcapture.scenario import Scenario
    from diffcapture.scenario_io import load_scenario, parse_override, scenario_from_dict

    s = load_scenario(args.scenario) if getattr(args, "scenario", None) else Scenario()
    for text in getattr(args, "overrides", []):
        s = scenario_from_dict(parse_override(text), s)
    return s


def floats(text: str) -> list[float]:
    """Comma-separated numbers, refused by name when they are not."""
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ScenarioError(f"{text!r}: expected comma-separated numbers") from None


def add_batch_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, metavar="S",
                   help="simulated seconds per rollout (default: simulation.duration, 60 s)")
    p.add_argument("--max-batch", type=int, metavar="N",
                   help="most rollouts in one chunk (default: 64 on a CPU, 8192 on a GPU)")
    p.add_argument("--no-resume", action="store_true",
                   help="ignore finished chunks of an earlier run and recompute them "
                        "(default: reuse them, the run resumes)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress output (default: a bar on a terminal, else a line "
                        "every few seconds, on stderr)")
    p.add_argument("--part", metavar="I/N",
                   help="compute only chunks c with c %% N == I, for N hosts or jobs sharing "
                        "--out; 'auto' takes I and N from jax.distributed (docs/scaling.md) "
                        "(default: every chunk)")


def _part(args):
    """(index, count) from --part, starting jax.distributed for 'auto'."""
    if not args.part:
        return None
    from diffcapture.sweep import GridError

    if args.part == "auto":
        import jax

        if not getattr(args, "_distributed", False):  # once per process
            jax.distributed.initialize()
            args._distributed = True
        return jax.process_index(), jax.process_count()
    try:
        i, n = (int(v) for v in args.part.split("/"))
    except ValueError:
        raise GridError(f"--part {args.part!r}: expected I/N, e.g. 0/4, or auto") from None
    if not (n >= 1 and 0 <= i < n):
        raise GridError(f"--part {args.part}: allowed 0 <= I < N")
    return i, n


def _sweep_parts(args, job):
    """Runs job(part); a part that finishes before the others waits for them under
    jax.distributed (process 0 then merges) or says how to merge later."""
    from diffcapture.sweep import IncompleteSweep

    part = _part(args)
    try:
        return job(part)
    except IncompleteSweep as err:
        if args.part != "auto":
            print(f"part {part[0]}/{part[1]} done: {err}")
            return None
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices("diffcapture sweep parts")
    if part[0] != 0:
        print(f"part {part[0]}/{part[1]} done; process 0 writes the results")
        return None
    return job(None)


def sweep_part(args):
    """(index, count) from --part, starting jax.distributed for 'auto'."""
    if not args.part:
        return None
    if args.part == "auto":
        import jax

        if not getattr(args, "_distributed", False):  # once per process
            jax.distributed.initialize()
            args._distributed = True
        return jax.process_index(), jax.process_count()
    try:
        i, n = (int(v) for v in args.part.split("/"))
    except ValueError:
        raise GridError(f"--part {args.part!r}: expected I/N, e.g. 0/4, or auto") from None
    if not (n >= 1 and 0 <= i < n):
        raise GridError(f"--part {args.part}: allowed 0 <= I < N")
    return i, n


def run_in_parts(args, job):
    """Runs job(part); a part that finishes before the others waits for them under
    jax.distributed (process 0 then merges) or says how to merge later."""
    from diffcapture.batch import IncompleteSweep

    part = sweep_part(args)
    try:
        return job(part)
    except IncompleteSweep as err:
        if args.part != "auto":
            print(f"part {part[0]}/{part[1]} done: {err}")
            return None
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices("diffcapture sweep parts")
    if part[0] != 0:
        print(f"part {part[0]}/{part[1]} done; process 0 writes the results")
        return None
    return job(None)


def progress_bar(args, label):
    if args.quiet:
        return None
    from diffcapture.batch import ProgressBar

    return ProgressBar(label)


def chunk_cache(args, out: Path):
    chunks = out / "chunks"
    if args.no_resume and chunks.exists():
        import shutil

        shutil.rmtree(chunks)
    return chunks


def duration_words(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
