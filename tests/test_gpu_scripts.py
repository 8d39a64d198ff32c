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
