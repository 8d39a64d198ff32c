"""diffcapture: a batched, differentiable MJX simulator of a two-arm space manipulator
making first contact with a tumbling target, and a gain-tuning workbench on top of it.

The public API, by name; each name is imported from its module on first use, so that
`import diffcapture` (and the command line's `--help`) does not import JAX.
"""

from __future__ import annotations

import importlib

# name -> the module that defines it.
_PUBLIC = {
    "ScenarioError": "errors", "GridError": "errors",
    "Scenario": "scenario",
    "load_scenario": "scenario_io", "scenario_from_dict": "scenario_io",
    "scenario_to_dict": "scenario_io", "scenario_to_toml": "scenario_io",
    "parse_override": "scenario_io", "apply_overrides": "scenario_io",
    "ModelBundle": "mjcf", "build_model": "mjcf", "export_mjcf": "mjcf",
    "Gains": "control", "ImpedanceGains": "control", "BasePDGains": "control",
    "make_gains": "control", "stack_gains": "control",
    "IMPEDANCE_FIELDS": "control", "BASE_PD_FIELDS": "control",
    "SIGNALS": "signals", "SIGNAL_INDEX": "signals", "Accumulators": "signals",
    "TargetInitialState": "conditions", "target_states": "conditions",
    "ApplicabilityLayout": "conditions", "table3_layout": "conditions",
    "fine_layout": "conditions", "ic_grid": "conditions", "ic_samples": "conditions",
    "ImpulseBound": "envelope", "layout_feasible": "envelope",
    "run_environment": "reports.common",
    "Rollout": "rollout", "RolloutResult": "rollout", "simulate": "rollout",
    "physics_step": "step", "SimState": "step",
    "Physics": "physics", "ContactParams": "physics", "ActuatorParams": "physics",
    "default_physics": "physics", "stack_physics": "physics",
    "broadcast_physics": "physics", "replace_physics": "physics",
    "scenario_with_physics": "physics", "actuator_arrays": "physics",
    "MeasurementNoise": "measurement",
    "signal_names": "signals", "actuator_names": "signals",
    "REQUIREMENTS": "requirements", "requirement_margins": "requirements",
    "COST_TERMS": "cost", "cost_eq15": "cost",
    "Evaluation": "evaluation", "evaluate": "evaluation",
    "GAIN_COLUMNS": "gains_io", "load_gains": "gains_io", "load_gains_row": "gains_io",
    "read_gain_tables": "gains_io", "gains_toml_text": "gains_io",
    "tables_from_gains": "gains_io", "tables_from_row": "gains_io",
    "scenario_gains": "gains_io", "gains_batch": "gains_io",
    "scenario_with_gains": "gains_io", "default_gain_tables": "gains_io",
    "GainGrid": "grids", "table2_grid": "grids", "table2_gains": "grids",
    "load_grid": "grids", "grid_from_toml_data": "grids",
    "run_batch": "batch", "BatchRun": "batch", "ChunkLayout": "batch",
    "ProgressBar": "progress", "estimate_seconds": "batch", "default_max_batch": "batch",
    "GridResult": "sweep", "ApplicabilityResult": "sweep", "run_grid": "sweep",
    "run_applicability": "sweep", "min_margin": "sweep",
    "TuneOptions": "tune_options", "GainSpace": "objective",
    "make_objective": "objective", "forward_value_and_grad": "objective",
    "Tuner": "tune", "TuneResult": "tune", "tune_gains": "tune",
    "parse_start": "tune", "perturbed_starts": "tune",
    "run_nominal": "nominal",
    "DispersionSpec": "dispersions", "load_spec": "dispersions",
    "spec_from_dict": "dispersions", "default_spec_path": "dispersions",
    "draw_samples": "dispersions", "Samples": "dispersions",
    "run_montecarlo": "montecarlo", "MonteCarloResult": "montecarlo",
    "wilson_interval": "montecarlo", "paired_difference_interval": "montecarlo",
    "repeated_nominal": "conditions",
    "Layout": "mjcf", "initial_state": "step", "make_template": "step",
    "requirement_penalty": "objective", "judged_margins": "objective", "cvar": "objective",
    "SEARCH_SPACES": "search_box", "GAIN_BOX": "search_box", "search_space": "search_box",
    "space_box": "search_box", "random_params": "search_box", "gains_of": "search_box",
    "gains_row": "search_box", "PopulationEvaluator": "search", "SearchTrace": "search",
    "run_to_budget": "search", "random_search": "search", "cma_es": "search", "CMAES": "search",
    "cma_generation": "search", "table3_pass_counts": "search",
    "cells_objective": "search", "AGGREGATES": "search",
    "objective_states": "search", "line_search_descent": "descent",
    "tuner_gradient": "descent", "SmoothedGradient": "descent",
    "parse_smoothing": "tune_options", "FORWARD_PRIMALS": "tune_options",
    "placed_abstract": "pytree",
    "gain_box": "search_box", "parse_box": "search_box",
    "start_params": "search_box", "flat_params": "search_box",
    "plot_search_traces": "plots.search", "entry_labels": "plots.search",
    "step_stages": "stages", "profile_state": "stages", "set_product_forms": "smallmath",
    "write_grid_outputs": "reports.sweeps", "write_applicability_outputs": "reports.sweeps",
    "write_history_csv": "reports.tuning", "write_text_file": "outputs",
    "plot_maps": "plots.maps", "plot_history": "plots.tuning",
    "CHOICES": "calibration", "sample_design": "calibration",
    "run_calibration": "calibration", "CalibrationResult": "calibration",
    "scenario_design": "calibration", "pareto_front": "calibration_analysis",
    "design_from_unit": "calibration", "unit_from_design": "calibration",
    "scenario_of_design": "calibration", "UnitCMAES": "cmaes", "fitness_ranks": "cmaes",
    "run_generation": "calibration_search", "CALIBRATION_OBJECTIVES": "calibration_search",
    "TARGET_AGREEMENT": "calibration", "TARGET_NARRATIVE_ERROR": "calibration",
    "chosen_point": "calibration_analysis", "sensitivity": "calibration_analysis",
    "write_calibration_outputs": "reports.calibration",
    "plot_calibration": "plots.calibration",
    "plot_calibration_search": "plots.calibration",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'diffcapture' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"diffcapture.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
