"""The control core: pure functions and small typed objects, no I/O.

Everything a node, the simulator, the benchmarks and the reproduction need
to compute a tracking command is importable from here.
"""

from .gains import ADPGains, BCGains, NHGains
from .geometry import (
    B_matrix,
    B_pinv,
    Error,
    basis,
    basis_jacobian,
    sroot,
    tracking_error,
    wrap_angle,
)
from .laws import (
    ADPUUB,
    LAW_NAMES,
    NUMPY,
    SCALAR,
    VARIANT,
    ADPFixedTime,
    ADPFixedTimeNH,
    Backstepping,
    FeedForward,
    Law,
    LawOutput,
    make_law,
)
from .metrics import PAPER_PERIODS, CostAccumulator, period_integral, settle_time
from .plant import DiffDrive, Limits, Pose2D, Saturated, saturate, unicycle_step
from .reference import (
    FigureEight,
    PiecewiseReference,
    ProfileError,
    ProfileReference,
    RefSample,
    Segment,
    Trajectory,
    hold_sample,
    paper_exp_reference,
    paper_sim_reference,
    parse_profile_csv,
)
from .scenarios import SCENARIOS, ParamsError, Scenario, apply_params, get_scenario
from .sim import SimResult, SimulationDiverged, simulate_continuous, simulate_sampled
from .step import StepResult, batch_step, control_step

__all__ = [
    "ADPGains",
    "BCGains",
    "NHGains",
    "VARIANT",
    "ADPFixedTimeNH",
    "B_matrix",
    "B_pinv",
    "Error",
    "basis",
    "basis_jacobian",
    "sroot",
    "tracking_error",
    "wrap_angle",
    "LAW_NAMES",
    "NUMPY",
    "SCALAR",
    "ADPFixedTime",
    "ADPUUB",
    "Backstepping",
    "FeedForward",
    "Law",
    "LawOutput",
    "make_law",
    "PAPER_PERIODS",
    "CostAccumulator",
    "period_integral",
    "settle_time",
    "DiffDrive",
    "Limits",
    "Pose2D",
    "Saturated",
    "saturate",
    "unicycle_step",
    "FigureEight",
    "PiecewiseReference",
    "ProfileError",
    "ProfileReference",
    "RefSample",
    "Trajectory",
    "Segment",
    "hold_sample",
    "paper_exp_reference",
    "paper_sim_reference",
    "parse_profile_csv",
    "SCENARIOS",
    "ParamsError",
    "Scenario",
    "apply_params",
    "get_scenario",
    "SimResult",
    "SimulationDiverged",
    "simulate_continuous",
    "simulate_sampled",
    "StepResult",
    "batch_step",
    "control_step",
]
