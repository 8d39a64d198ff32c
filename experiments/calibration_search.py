"""Search the calibration's open modelling choices for the most Table 2 agreement the
model family reaches within their stated ranges: CMA-ES on the choices' unit cube, each
generation one batch of population x 36 rollouts (Table 2's 35 sets and the worst case;
the nominal case is set 8).

    python experiments/calibration_search.py --population 64 --generations 60 \
        --set simulation.dynamics='"fused"' --out runs/calibration-search     # a GPU
    python experiments/calibration_search.py --population 4 --generations 2 \
        --duration 0.5 --out runs/calibration-search-smoke                   # a CPU

A diagnostic, not a way to choose defaults (docs/calibration.md, "Searching the
choices for the targets"). `--objective agreement+narrative` ranks by the disagreeing
fraction plus the nominal-narrative error instead, and `--objective targets` by how far
a combination is from meeting the three calibration targets at once (32 of 35, the
narrative within 20 %, the worst case's pattern; 0 where all are met). It starts from
the scenario's own choices (`--start defaults`, scored in generation 0) or the cube's
centre.

Resumable: after every generation the search state goes to OUT/checkpoint.npz and every
candidate to OUT/history.jsonl and history.csv; a rerun with the same arguments goes on
from there (a larger --generations or --budget-s extends it), and an interrupted
generation reuses its finished chunks. Writes summary.json (the best combination, the
device), best.toml (its scenario) and search.png.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

from diffcapture import (CALIBRATION_OBJECTIVES, CHOICES, Scenario, ScenarioError,
                         TARGET_AGREEMENT, TARGET_NARRATIVE_ERROR, UnitCMAES,
                         apply_overrides, load_scenario, plot_calibration_search,
                         run_generation, scenario_design, scenario_of_design,
                         scenario_to_toml, unit_from_design, write_text_file)

# Arguments that define the search: a rerun must repeat them to resume it.
SEARCH_ARGS = ("population", "sigma", "seed", "objective", "start", "duration",
               "max_batch", "scenario", "overrides")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--population", type=int, default=32)
    p.add_argument("--generations", type=int, default=20,
                   help="stop after this many generations in all (default 20)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="start no generation that would end past this many seconds of "
                        "this process (default: no limit)")
    p.add_argument("--sigma", type=float, default=0.2, help="CMA-ES step, cube units")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objective", default="agreement", choices=CALIBRATION_OBJECTIVES)
    p.add_argument("--start", default="defaults", choices=("defaults", "centre"))
    p.add_argument("--duration", type=float, default=None, help="s (default 60)")
    p.add_argument("--max-batch", type=int, default=None)
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="scenario TOML (default: the built-in one); with --start "
                        "defaults its own choices are where the search starts, e.g. "
                        "another search's best.toml")
    p.add_argument("--set", action="append", default=[], dest="overrides",
                   metavar="SECTION.KEY=VALUE")
    p.add_argument("--out", default="runs/calibration-search")
    args = p.parse_args(argv)
    if args.generations < 1:
        p.error(f"--generations {args.generations}: allowed >= 1")
    return args


def resume(out: Path, config: dict, opt: UnitCMAES) -> tuple[int, list[dict]]:
    """The generation to go on from and the history so far (0, [] for a new search)."""
    cfg_file, ckpt = out / "config.json", out / "checkpoint.npz"
    if not cfg_file.exists():
        return 0, []
    saved = json.loads(cfg_file.read_text())
    changed = [k for k in SEARCH_ARGS if saved.get(k) != config.get(k)]
    if changed:
        raise ScenarioError(f"{out} holds a search with other {', '.join(changed)} "
                            f"({', '.join(f'{k}={saved.get(k)!r}' for k in changed)}): "
                            "repeat them to resume it, or choose another --out")
    if not ckpt.exists():
        return 0, []
    with np.load(ckpt) as z:
        arrays = dict(z)
    opt.load_state_arrays(arrays)
    done = int(arrays["generation"])
    history_file = out / "history.jsonl"
    rows = ([json.loads(line) for line in history_file.read_text().splitlines() if line]
            if history_file.exists() else [])
    return done, [r for r in rows if r["generation"] < done]


def save_checkpoint(out: Path, opt: UnitCMAES, generation: int) -> None:
    """The search after `generation` generations, written beside its name and renamed."""
    tmp = out / ".checkpoint.tmp.npz"
    np.savez(tmp, generation=np.int64(generation), **opt.state_arrays())
    tmp.replace(out / "checkpoint.npz")


def csv_text(rows: list[dict]) -> str:
    keys = list(rows[0])
    lines = [",".join(keys)]
    lines += [",".join(str(r[k]).lower() if isinstance(r[k], bool) else str(r[k])
                       for k in keys) for r in rows]
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, scenario: Scenario, rows: list[dict], config: dict,
                  walls: list[float], generations: int) -> dict:
    """history, summary.json, best.toml and search.png from every candidate so far."""
    write_text_file(out / "history.jsonl", "".join(json.dumps(r) + "\n" for r in rows),
                    record=False)
    write_text_file(out / "history.csv", csv_text(rows), record=False)
    losses = np.asarray([r["loss"] for r in rows])
    agree = np.asarray([r["table2_agree"] for r in rows])
    err = np.asarray([r["narrative_error"] for r in rows])
    best = rows[int(np.argmin(losses))]
    one = {c.name: np.asarray([best[c.name]]) for c in CHOICES}
    write_text_file(out / "best.toml", f"# calibration search: generation "
                    f"{best['generation']}, candidate {best['candidate']}\n"
                    + scenario_to_toml(scenario_of_design(scenario, one)), record=False)
    plot_calibration_search([r["generation"] for r in rows], agree, err,
                            out / "search.png")
    dev = jax.devices()[0]
    summary = {
        "device": dev.device_kind, "platform": dev.platform, "config": config,
        "generations": generations, "candidates": len(rows),
        "rollouts": len(rows) * 36, "generation_wall_s": walls,
        "best": best, "best_agreement": int(agree.max()),
        "candidates_with_agreement": {int(a): int(np.sum(agree == a))
                                      for a in np.unique(agree)},
        "smallest_narrative_error": float(err.min()),
        "meets_targets": int(np.sum((agree >= TARGET_AGREEMENT)
                                    & (err <= TARGET_NARRATIVE_ERROR) & np.asarray(
            [r["worst_case_as_paper"] for r in rows]))),
    }
    write_text_file(out / "summary.json", json.dumps(summary, indent=1), record=False)
    return summary


def main(argv=None) -> None:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scenario = apply_overrides(load_scenario(args.scenario) if args.scenario else Scenario(),
                               args.overrides)
    config = {k: getattr(args, k) for k in SEARCH_ARGS}
    centre = (unit_from_design(scenario_design(scenario))[0]
              if args.start == "defaults" else None)
    opt = UnitCMAES(len(CHOICES), args.population, args.seed, args.sigma, centre)
    done, rows = resume(out, config, opt)
    write_text_file(out / "config.json", json.dumps(config, indent=1), record=False)
    t0, walls, last = time.perf_counter(), [], 0.0
    for g in range(done, args.generations):
        if args.budget_s is not None and walls and (
                time.perf_counter() - t0 + last > args.budget_s):
            print(f"budget of {args.budget_s:g} s reached", file=sys.stderr)
            break
        unit = opt.ask(first=centre if g == 0 else None)
        cache = out / "chunks" / f"generation_{g:04d}"
        gen = run_generation(scenario, unit, args.objective, duration=args.duration,
                             max_batch=args.max_batch, cache_dir=cache)
        opt.tell(gen.losses)
        rows += gen.rows(g)
        walls.append(gen.wall_s)
        last = gen.wall_s
        summary = write_outputs(out, scenario, rows, config, walls, g + 1)
        save_checkpoint(out, opt, g + 1)
        shutil.rmtree(cache, ignore_errors=True)
        b = summary["best"]
        print(f"generation {g}: best agreement this generation "
              f"{gen.result.agreement.max()}, "
              f"overall {summary['best_agreement']} (loss {b['loss']:.4f}, narrative "
              f"error {b['narrative_error']:.3f}); {gen.wall_s:.1f} s", flush=True)
    if rows:
        summary = json.loads((out / "summary.json").read_text())
        print(f"best agreement {summary['best_agreement']} of 35 over "
              f"{summary['candidates']} candidates; device {summary['device']}")


if __name__ == "__main__":
    try:
        main()
    except ScenarioError as e:
        print(f"calibration_search: {e}", file=sys.stderr)
        sys.exit(2)
