"""Progress output that a user can trust, checked on a clock the test drives: lines on a
stream that is not a terminal, an ETA from the measured rate (not counting compilation
or chunks reused from an earlier run), the resume and compile lines."""

from __future__ import annotations

import io

from diffcapture.progress import COMPILE_SECONDS, ProgressBar


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def bar(**kw):
    clock, stream = Clock(), io.StringIO()
    return ProgressBar("grid", stream=stream, clock=clock, **kw), clock, stream


def test_lines_every_few_seconds_without_a_terminal():
    b, clock, stream = bar(every_s=5.0)
    for t, done in ((30.0, 0.25), (31.0, 0.5), (32.0, 0.75), (37.5, 1.0)):
        clock.t = t
        b(done, 2)
    lines = stream.getvalue().splitlines()
    # 30 s: the first update prints; 31 and 32 s are within 5 s of it; 37.5 s prints.
    assert len(lines) == 2
    assert lines[0] == "grid: 0.2/2 chunks, elapsed 0:00:30, ETA ?"
    # Rate from 30 s to 37.5 s: 0.75 chunk in 7.5 s, so the remaining 1 chunk takes 10 s.
    assert lines[1] == "grid: 1.0/2 chunks, elapsed 0:00:38, ETA 0:00:10"
    clock.t = 38.0
    b(2.0, 2)  # the final update always prints, however soon
    assert stream.getvalue().splitlines()[-1] == "grid: 2.0/2 chunks, elapsed 0:00:38, ETA 0:00:00"


def test_eta_leaves_out_reused_chunks_and_compilation():
    b, clock, stream = bar(every_s=0.0)
    clock.t = 0.1
    b(1.0, 4)  # chunk 0 loaded from disk: a whole number with no fraction before it
    clock.t = 20.0
    b(1.5, 4)  # after a 20 s compile: the first computed update, no rate yet
    clock.t = 30.0
    b(2.0, 4)  # 0.5 chunk in 10 s: the remaining 2 chunks take 40 s
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2  # the loaded chunk prints nothing (the resume line tells it)
    assert lines[0] == "grid: 1.5/4 chunks, elapsed 0:00:20, ETA ?"
    assert lines[1] == "grid: 2.0/4 chunks, elapsed 0:00:30, ETA 0:00:40"


def test_resume_and_compile_lines():
    b, _, stream = bar()
    b.resumed(0, 5)
    assert stream.getvalue() == ""  # nothing reused, nothing said
    b.resumed(3, 5, "runs/grid/chunks/abc")
    b.compiling("the rollout of 64 x 60 s", backend="cpu")
    lines = stream.getvalue().splitlines()
    assert lines[0] == ("grid: resuming: 3 of 5 chunks reused from an earlier run "
                        "(runs/grid/chunks/abc); computing the other 2")
    seconds, source = COMPILE_SECONDS[("cpu", "sweep")]
    assert lines[1].startswith(f"grid: compiling the rollout of 64 x 60 s (about "
                               f"{seconds:.0f} s on a first run, measured on {source}")


def test_simulated_seconds_unit_for_the_nominal_job():
    clock, stream = Clock(), io.StringIO()
    b = ProgressBar("nominal", stream=stream, clock=clock, unit="s simulated",
                    chunked=False, every_s=0.0)
    for t, done in ((13.0, 4.0), (14.0, 8.0)):  # whole numbers are not "loaded" here
        clock.t = t
        b(done, 60.0)
    # 4 simulated seconds per wall second: 52 s left take 13 s.
    assert stream.getvalue().splitlines()[-1] == (
        "nominal: 8.0/60 s simulated, elapsed 0:00:14, ETA 0:00:13")
