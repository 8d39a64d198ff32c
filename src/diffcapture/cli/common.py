"""What the commands share: the scenario options, the batch options of the sweeps, where
the grid's best set is found, and small parsers. Nothing heavy is imported at module
level (see the package docstring)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from diffcapture.errors import GridError, ScenarioError

# Where `grid` writes by default and where `range`, `nominal` and `tune` look for its best
# set when no gains file is given.
DEFAULT_GRID_DIR = Path("runs") / "grid"
DEFAULT_RANGE_DIR = Path("runs") / "range"
GRID_BEST = DEFAULT_GRID_DIR / "best.toml"


def implicit_grid_best(scenario, job: str, flag: str = "--gains") -> Path | None:
    """The grid's best set (GRID_BEST) as the gains of a job given no gains file, if it
    exists and the scenario's own [impedance] and [base_pd] are the built-in defaults.
    Gains set in the scenario (by --scenario or --set) are the user's choice and win over
    a file picked up only because it is there; the job then says it left the file out."""
    from diffcapture.scenario import Scenario

    if not GRID_BEST.exists():
        return None
    defaults = Scenario()
    if scenario.impedance == defaults.impedance and scenario.base_pd == defaults.base_pd:
        return GRID_BEST
    print(f"{job}: the scenario's own [impedance] and [base_pd] (set by --scenario or --set) "
          f"are used, not {GRID_BEST} (pass {flag} {GRID_BEST} to use it)", file=sys.stderr)
    return None


def gains_files_or_grid_best(paths, scenario, job: str) -> list[str]:
    """The --gains files of a job that takes several; with none, the grid's best set
    where `implicit_grid_best` takes it, else none (the job runs the scenario's own
    gains). Says which on stdout."""
    paths = list(paths)
    if not paths and (grid_best := implicit_grid_best(scenario, job)) is not None:
        print(f"gains: {grid_best} (the grid's best set)")
        return [str(grid_best)]
    if not paths:
        print("gains: the scenario's [impedance] and [base_pd] values")
    return paths


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """--scenario FILE and --set section.key=value, shared by every job."""
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML file, e.g. one written by `diffcapture scenario --write` "
                        "(default: the built-in scenario, the paper's system)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   dest="overrides", help="override one scenario value, in the unit its key names (SI unless "
                        "the key ends in _deg, _cm_s or _deg_s), e.g. target.mass=3000; "
                        "applied after --scenario, repeatable (default: none)")


def scenario_from_args(args, *, face_notes: bool = True, dynamics_hint: bool = False):
    """The scenario of --scenario (or the defaults) with every --set applied in order.
    With `face_notes`, a plate that misses the target's face is noted on stderr
    (`mjcf.plate_face_notes`; off for jobs that would import MuJoCo for nothing else);
    with `dynamics_hint` (jobs of forward rollouts or forward-mode gradients), so is the
    faster dynamics a GPU could use (`fused_dynamics_hint`)."""
    from diffcapture.scenario import Scenario
    from diffcapture.scenario_io import apply_overrides, load_scenario

    s = load_scenario(args.scenario) if getattr(args, "scenario", None) else Scenario()
    s = apply_overrides(s, getattr(args, "overrides", []))
    notes = []
    if face_notes:
        from diffcapture.mjcf import plate_face_notes

        notes += plate_face_notes(s)
    if dynamics_hint:
        import jax

        hint = fused_dynamics_hint(s, jax.default_backend())
        notes += [hint] if hint else []
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    return s


def fused_dynamics_hint(scenario, backend: str) -> str | None:
    """On a GPU, with MJX's stages (the default) and a model the fused dynamics covers,
    the line that says what `simulation.dynamics = "fused"` would save; else None. The
    two compute the same dynamics (to float64 rounding), but MJX's GPU step is a chain of
    about 120 small kernels, so forward runs and forward-mode gradients take 2.5-3 times
    as long (one H200, 2026-12-24, docs/benchmarks.md). Not the default, since MJX's stages
    are the reference the package's gradients go through and are faster on a CPU."""
    if backend != "gpu" or scenario.simulation.dynamics != "mjx" or \
            scenario.contact.law != "penalty":
        return None
    return ("on a GPU, --set simulation.dynamics='\"fused\"' computes the same dynamics "
            "about 2.5-3 times faster for forward runs and forward-mode gradients "
            "(docs/benchmarks.md)")


def floats(text: str) -> list[float]:
    """Comma-separated numbers, refused by name when they are not."""
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ScenarioError(f"{text!r}: expected comma-separated numbers") from None


# Most simulated steps per rollout a command runs without --max-steps: the paper's 60 s
# at the default 2 ms is 30 000 steps; 200 000 (400 s at 2 ms) leaves room for longer or
# finer studies, while a typo in simulation.dt or --duration (dt = 1e-6 s is 6e7 steps
# for 60 s, days of CPU time for a grid) is refused before anything is compiled.
DEFAULT_MAX_STEPS = 200_000
# Most rollouts a chunk may hold, and most cells of a --fine map.
MAX_BATCH_LIMIT = 1_000_000


def add_safety_arguments(p: argparse.ArgumentParser, *, duration: bool = True) -> None:
    """--force, --max-steps and --allow-short, shared by every job that simulates."""
    p.add_argument("--force", action="store_true",
                   help="overwrite files in --out that this tool did not write (default: "
                        "refuse, naming the file)")
    p.add_argument("--max-steps", type=int, metavar="N", default=None,
                   help=f"allow rollouts of up to N steps (default {DEFAULT_MAX_STEPS})")
    if duration:
        p.add_argument("--allow-short", action="store_true",
                       help="run a duration shorter than requirements.hold_time; "
                            "requirement 5 (hold) is then reported as not judged (default: "
                            "refuse such a duration)")


def check_number(name: str, value, *, lo: float | None = None, hi: float | None = None,
                 integer: bool = False, lo_open: bool = False):
    """A command-line number: finite, an integer if asked, inside [lo, hi] (lo excluded
    with lo_open); refused by name with the allowed range."""
    kind = "an integer" if integer else "a number"
    lo_text = "-inf" if lo is None else f"{lo:g}"
    hi_text = "inf" if hi is None else f"{hi:g}"
    allowed = f"{kind} in {'(' if lo_open else '['}{lo_text}, {hi_text}]"
    from diffcapture.scenario import is_finite

    ok = (is_finite(value) and (not integer or float(value).is_integer())
          and (lo is None or (value > lo if lo_open else value >= lo))
          and (hi is None or value <= hi))
    if not ok:
        raise ScenarioError(f"{name} = {value!r} is out of range: allowed {allowed}")
    return value


def run_duration(args, scenario, duration=None) -> float:
    """The simulated seconds of a job (--duration or the scenario's), checked: finite,
    at least one step, within the step budget, and no shorter than the hold time unless
    --allow-short."""
    from diffcapture.scenario import check_duration

    given = getattr(args, "duration", None) if duration is None else duration
    name = "--duration" if given is not None else "simulation.duration"
    value = scenario.simulation.duration if given is None else given
    value = check_duration(name, value, scenario.simulation.dt)
    steps = int(round(value / scenario.simulation.dt))
    budget = DEFAULT_MAX_STEPS
    if getattr(args, "max_steps", None) is not None:
        budget = check_number("--max-steps", args.max_steps, lo=1, integer=True)
    if steps > budget:
        raise ScenarioError(
            f"{name} = {value:g} s at simulation.dt = {scenario.simulation.dt:g} s is "
            f"{steps} steps per rollout: allowed at most {budget} (pass --max-steps "
            f"{steps} to run it)")
    hold = scenario.requirements.hold_time
    if value < hold and not getattr(args, "allow_short", False):
        raise ScenarioError(
            f"{name} = {value:g} s is shorter than requirements.hold_time = {hold:g} s, so "
            "requirement 5 (hold) cannot be judged: allowed >= the hold time, or pass "
            "--allow-short to run it with requirement 5 reported as not judged")
    return value


def short_of_hold(scenario, duration: float) -> bool:
    return duration < scenario.requirements.hold_time


def not_judged(scenario, duration: float) -> tuple[str, ...]:
    """The requirements a run of `duration` leaves unjudged: the hold, for a run shorter
    than the hold time (which run_duration lets through only with --allow-short), and
    the actuators, when they are not limited or requirement 6 is switched off
    (`requirements.actuators_judged`; their margin would read +inf)."""
    from diffcapture.requirements import actuators_judged

    return ((("hold",) if short_of_hold(scenario, duration) else ())
            + (() if actuators_judged(scenario) else ("actuators",)))


def say_hold_not_judged(scenario, duration: float) -> None:
    """The line each job prints when the hold is not judged."""
    if short_of_hold(scenario, duration):
        print(f"requirement 5 (hold) not judged: {duration:g} s is shorter than the "
              f"hold time {scenario.requirements.hold_time:g} s")


def out_folder(args, names) -> Path:
    """--out checked before any work: a folder (or one that can be created), and none of
    `names` a file the tool did not write there, unless --force."""
    from diffcapture.outputs import check_output_folder

    return check_output_folder(args.out, names, force=getattr(args, "force", False))


def check_max_batch(args) -> None:
    if getattr(args, "max_batch", None) is not None:
        check_number("--max-batch", args.max_batch, lo=1, hi=MAX_BATCH_LIMIT, integer=True)


def add_batch_arguments(p: argparse.ArgumentParser, *, parts: bool = True) -> None:
    """--duration, --max-batch, --no-resume, --quiet, --part (unless `parts` is False:
    a job that cannot be split over hosts) and the safety options, for every job that
    runs batches."""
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
    if parts:
        p.add_argument("--part", metavar="I/N",
                       help="compute only chunks c with c %% N == I, for N hosts or jobs "
                            "sharing --out; 'auto' takes I and N from jax.distributed "
                            "(docs/scaling.md) (default: every chunk)")
    add_safety_arguments(p)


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
    from diffcapture.progress import ProgressBar

    return ProgressBar(label)


def chunk_cache(args, out: Path):
    """out/chunks; with --no-resume, the chunk files the tool wrote there are removed
    first (files it did not write are kept, and named)."""
    import sys

    from diffcapture.outputs import OutputPathError

    chunks = out / "chunks"
    if chunks.exists() and not chunks.is_dir():
        raise OutputPathError(f"{chunks}: is a file where the chunk folder goes; move it away")
    if args.no_resume and chunks.exists():
        from diffcapture.outputs import remove_written_tree

        for p in remove_written_tree(chunks):
            print(f"--no-resume: kept {p} (not written by this tool)", file=sys.stderr)
    return chunks


def duration_words(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
