"""The GPU scripts of benchmarks/ are sound before a GPU ever runs them.

GPU time is scarce, and a typo in one of them costs the whole run. So, on the CPU:
bash parses every script, every benchmark a script runs exists, and every option a
script passes to one is an option that benchmark's argument parser knows.
"""

from __future__ import annotations

import re
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = sorted((ROOT / "benchmarks").glob("*.sh"))


def _expand(text: str) -> str:
    """The script with each `$name` or `${name}` of a quoted assignment `name="..."`
    replaced by its value (commands kept in variables, such as a benchmark and its
    common options, are then checked like the rest)."""
    values = dict(re.findall(r'^(\w+)="([^"]*)"\s*$', text, re.M))
    for _ in range(3):  # values may name other variables
        for name, value in values.items():
            text = re.sub(rf"\$(?:{name}\b|\{{{name}\}})", lambda _m: value, text)
    return text


def _commands(text: str) -> list[tuple[str, list[str]]]:
    """(benchmark file name, its option names) for each python3 call of a script, with
    its variables expanded, continued lines joined and comments dropped."""
    joined = re.sub(r"\\\n", " ", _expand(text))
    lines = [line.split("#", 1)[0] if not line.lstrip().startswith("#") else ""
             for line in joined.splitlines()]
    out = []
    for line in lines:
        for m in re.finditer(r"python3 (\S+\.py)((?:\s+(?!;|&&|\|\||>)\S+)*)", line):
            name = Path(m.group(1)).name
            options = [tok.split("=", 1)[0] for tok in m.group(2).split()
                       if tok.startswith("--")]
            out.append((name, options))
    return out


@cache
def _help(name: str) -> str:
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / name), "--help"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, f"{name} --help failed: {run.stderr[-2000:]}"
    return run.stdout


def _unknown_options(name: str, options: list[str]) -> list[str]:
    """The options that benchmark `name`'s --help does not list as a whole word."""
    text = _help(name)
    return [o for o in options
            if not re.search(rf"(?<![\w-]){re.escape(o)}(?![\w-])", text)]


def test_every_gpu_script_is_found():
    assert {p.name for p in SCRIPTS} >= {"gpu_env.sh", "gpu_latency.sh", "gpu_loop.sh"}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_parses(script):
    run = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_runs_existing_benchmarks_with_known_options(script):
    for name, options in _commands(script.read_text()):
        assert (ROOT / "benchmarks" / name).is_file(), f"{script.name} runs missing {name}"
        unknown = _unknown_options(name, options)
        assert not unknown, f"{script.name}: {name} does not take {unknown}"


def test_option_check_catches_a_wrong_option():
    """The check above can fail: a misspelt option is reported."""
    text = "python3 benchmarks/throughput.py --batches 1 --stepz 1000 --out x\n"
    (name, options), = _commands(text)
    assert name == "throughput.py" and options == ["--batches", "--stepz", "--out"]
    assert _unknown_options(name, options) == ["--stepz"]
    # A command kept in a variable is checked where it runs, with what is added there.
    text = 'f="--set a=b"\ntp="python3 $here/sweep_speed.py --map 2 2 $f"\nrun 9 $tp --tagz x\n'
    assert _commands(text)[-1] == ("sweep_speed.py", ["--map", "--set", "--tagz"])


# Stand-ins for a GPU host: `nvidia-smi` names a card; `python3` runs the script's own
# inline Python for real and, for a benchmark, logs its arguments and (for throughput.py)
# writes a result file whose batch-1 step time (us) is read from US_<variant>.
_STUB_SMI = "#!/bin/sh\necho Stub GPU\n"
_STUB_PYTHON = """#!/bin/bash
if [[ $1 == "-" ]]; then exec "$REAL_PYTHON" "$@"; fi
echo "BENCH $* PYTHONPATH=${PYTHONPATH:-} XLA_FLAGS=${XLA_FLAGS:-}"
tag=""; out=""; prev=""
for a in "$@"; do
  [[ $prev == --tag ]] && tag=$a
  [[ $prev == --out ]] && out=$a
  prev=$a
done
if [[ $1 == *throughput.py ]]; then
  var=US_${tag#loop-}
  us=${!var:-}
  [[ -n $us ]] && echo "{\\"runs\\": [{\\"forward\\": [{\\"batch\\": 1, \\"step_latency_ms\\": $(
    "$REAL_PYTHON" -c "print($us / 1000)")}]}]}" > "$out/throughput-stub-$tag.json"
fi
exit 0
"""


def _run_loop(tmp_path, step_us: dict[str, float], **env) -> tuple[list[str], str]:
    """gpu_loop.sh with the stand-ins; (the benchmark lines of its log, the log)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in (("nvidia-smi", _STUB_SMI), ("python3", _STUB_PYTHON)):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    out = tmp_path / "out"
    run_env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "REAL_PYTHON": sys.executable,
               "WALL_S": "560", **{f"US_{k}": str(v) for k, v in step_us.items()}, **env}
    run = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_loop.sh"), str(out)],
                         env=run_env, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    log = (out / "log.txt").read_text()
    return [line for line in log.splitlines() if line.startswith("BENCH ")], log


def test_loop_chooses_the_fastest_loop_form_never_a_period_or_the_base(tmp_path):
    # The controller every four steps and the other commit's code are fastest here, but
    # they are another control law and another commit: compared, never chosen.
    us = {"plain": 120, "unroll4": 105, "period2": 101, "base": 90, "graph": 110,
          "period4": 80, "unroll2": 112, "unroll8": 107}
    bench, log = _run_loop(tmp_path, us, BASE_SRC="/elsewhere/src")
    assert "batch-1 step, period4: 80.00 us" in log and "batch-1 step, base: 90.00 us" in log
    # First choice among plain and unroll4, for the grid and the gradient; the second,
    # among all five loop forms, for the profile.
    assert log.count("fastest: unroll4") == 2
    names = [line.split()[1].rsplit("/", 1)[-1] for line in bench]
    # plain and unroll4 first, then the grid and the gradient (both forms), before any
    # other variant
    assert names[:5] == ["throughput.py", "throughput.py", "sweep_speed.py", "tune_speed.py",
                         "tune_speed.py"]
    assert "--forward-primal per_direction" in bench[4]
    assert names[5:11] == ["throughput.py"] * 6
    assert names[-3:] == ["profile_step.py", "sweep_speed.py", "tune_speed.py"]
    later = [line for line in bench if not line.split()[1].endswith("throughput.py")]
    assert all("simulation.scan_unroll=4" in line and "WHILE" not in line for line in later)
    assert sum("controller.period_steps=2" in line for line in later) == 2
    # The controller every two steps is timed with four periods an iteration, as unroll4.
    period2, = [line for line in bench if "--tag loop-period2" in line]
    assert "--period-steps 2" in period2 and "simulation.scan_unroll=4" in period2
    # Only the base run sees the other source first on its path.
    base = [line for line in bench if "--tag loop-base" in line]
    assert len(base) == 1 and "PYTHONPATH=/elsewhere/src" in base[0]
    assert not any("/elsewhere/src" in line for line in bench if line not in base)


def test_loop_falls_back_to_plain_and_skips_the_base_without_one(tmp_path):
    # No throughput run leaves a batch-1 row: every later command uses the plain loop.
    bench, log = _run_loop(tmp_path, {}, BASELINE_STEPS="0")
    assert log.count("fastest: plain") == 2
    assert "batch-1 step, plain: no result" in log
    assert not any("--tag loop-base" in line for line in bench)
    assert "--baseline-steps 0" in bench[0]
    assert not any("scan_unroll" in line or "WHILE" in line
                   for line in bench if not line.split()[1].endswith("throughput.py"))
    # The graph variant does run with XLA's while loops in the CUDA graph.
    assert any("--tag loop-graph" in line and "WHILE,CONDITIONAL" in line for line in bench)


def test_loop_keeps_the_plain_loop_unless_another_form_saves_a_tenth(tmp_path):
    # As on the H200 of 2026-12-24: four periods an iteration 2 % faster, which does not
    # pay for their longer compilation; eight periods 10.8 % faster do, for the profile.
    us = {"plain": 79.0, "unroll4": 77.4, "unroll8": 70.5, "graph": 78.0, "unroll2": 78.5}
    bench, log = _run_loop(tmp_path, us)
    assert log.count("fastest: plain") == 1 and log.count("fastest: unroll8") == 1
    grid = [line for line in bench if "sweep_speed.py" in line][0]
    gradients = [line for line in bench if "tune_speed.py" in line][:2]
    assert all("scan_unroll" not in line for line in [grid, *gradients])
    profile, = [line for line in bench if "profile_step.py" in line]
    assert "simulation.scan_unroll=8" in profile


def test_loop_chooses_the_graph_for_the_profile_when_it_is_fastest(tmp_path):
    us = {"plain": 120, "unroll4": 105, "graph": 95, "unroll2": 112}
    bench, log = _run_loop(tmp_path, us)
    assert log.count("fastest: unroll4") == 1 and log.count("fastest: graph") == 1
    profile, = [line for line in bench if "profile_step.py" in line]
    assert "WHILE,CONDITIONAL" in profile and "scan_unroll" not in profile


def test_loop_chooses_eight_periods_for_the_profile_when_they_are_fastest(tmp_path):
    us = {"plain": 120, "unroll4": 105, "unroll8": 99, "graph": 110, "unroll2": 112}
    bench, log = _run_loop(tmp_path, us)
    assert "batch-1 step, unroll8: 99.00 us" in log
    assert log.count("fastest: unroll4") == 1 and log.count("fastest: unroll8") == 1
    profile, = [line for line in bench if "profile_step.py" in line]
    assert "simulation.scan_unroll=8" in profile and "WHILE" not in profile
