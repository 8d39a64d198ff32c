"""diffcapture: a batched, differentiable MJX simulator of a two-arm space manipulator
making first contact with a tumbling target, and a gain-tuning workbench on top of it.

The public API, one name a line.
"""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints a line on import when its optional Warp backend is absent; the JAX
# backend used here does not need it.
with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401

from diffcapture.scenario import Scenario
from diffcapture.scenario import ScenarioError
from diffcapture.scenario import load_scenario
from diffcapture.scenario import scenario_from_dict
from diffcapture.mjcf import ModelBundle
from diffcapture.mjcf import build_model
from diffcapture.mjcf import export_mjcf
from diffcapture.control import Gains
from diffcapture.control import ImpedanceGains
from diffcapture.control import BasePDGains
from diffcapture.control import make_gains
from diffcapture.control import stack_gains
from diffcapture.rollout import SIGNALS
from diffcapture.rollout import Rollout
from diffcapture.rollout import RolloutResult
from diffcapture.rollout import TargetInitialState
from diffcapture.rollout import simulate
from diffcapture.requirements import REQUIREMENTS
from diffcapture.requirements import requirement_margins
from diffcapture.cost import COST_TERMS
from diffcapture.cost import cost_eq15
from diffcapture.evaluation import Evaluation
from diffcapture.evaluation import evaluate
from diffcapture.sweep import GainGrid
from diffcapture.sweep import GridError
from diffcapture.sweep import table2_grid
from diffcapture.sweep import load_grid
from diffcapture.sweep import run_grid
from diffcapture.sweep import run_applicability
from diffcapture.sweep import run_batch
from diffcapture.sweep import table3_layout
from diffcapture.sweep import fine_layout
from diffcapture.tune import TuneOptions
from diffcapture.tune import TuneResult
from diffcapture.tune import Tuner
from diffcapture.tune import tune_gains
from diffcapture.tune import load_gains_toml
from diffcapture.gains_file import load_gains
