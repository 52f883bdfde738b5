"""piezojax: a differentiable JAX simulator of a piezoelectric actuator with Bouc-Wen hysteresis
pressing on a deformable object, under a nonlinear observer and a barrier-Lyapunov saturated force
controller (Flores & Rakotondrabe, IEEE L-CSS 2023). The public API is listed in ``__all__``."""

import piezojax._clock  # noqa: F401  (first: the import-time origin of run.timings)
from piezojax._xla.cache import enable_compile_cache
from piezojax._xla.flags import use_small_loops
from piezojax.config.compare import CompareSpec, load_compare_config
from piezojax.config.fit import load_fit_config
from piezojax.config.tune import load_tune_config, parse_tune_config
from piezojax.gradients.strategy import Auto, ForwardSensitivity, Reverse
from piezojax.identify.compare import compare_models
from piezojax.identify.engine import FitResult, fit
from piezojax.identify.hysteresis import HYSTERESIS_MODELS
from piezojax.identify.model import FitError, FitOptions, Model, ParamSpec
from piezojax.identify.models import (
    DISPLACEMENT,
    FORCE,
    OSCILLATOR,
    force_combinations,
    force_physical,
)
from piezojax.identify.records import Record, load_record
from piezojax.identify.simulate import predict
from piezojax.models.bouc_wen import bouc_wen_rate
from piezojax.models.controllers import (
    CONTROLLER_KINDS,
    ControllerGains,
    check_controller,
    control_law,
)
from piezojax.models.drive_plants import CreepPlantParams, PIPlantParams, TwoPolePlantParams
from piezojax.models.nonsmooth import barrier_ratio, saturation
from piezojax.models.observer import (
    InfeasibleObserverError,
    ObserverGains,
    check_observer,
    error_eigenvalues,
    observer_gain,
    solve_S,
)
from piezojax.models.params import (
    ForceCoefficients,
    GeneralizedPlantParams,
    PlantParams,
    check_plant,
    force_coefficients,
    parameter_set,
)
from piezojax.models.signals import Constant, PaperDisturbance, SignalSum, Squdel, Step, SumOfSines
from piezojax.sim.diagnostics import SimulationDiverged
from piezojax.sim.loop import LoopCarry, LoopParams, Scenario, init, prepare, stage_inputs, step
from piezojax.sim.metrics import trajectory_metrics
from piezojax.sim.run import Trajectory, online_metrics, simulate
from piezojax.sim.settings import SIGNAL_NAMES, SimSettings
from piezojax.studies.attack import (
    AttackSpec,
    KnotDisturbance,
    bisect,
    gradient_attack,
    random_search,
    without_attacker,
)
from piezojax.studies.gains import GainMap
from piezojax.studies.objective import Objective
from piezojax.studies.scenarios import (
    CompositeDisturbance,
    DisturbanceFamily,
    Draw,
    PlantUncertainty,
    ScenarioDistribution,
    draw_batch,
    noise_sequence,
)
from piezojax.studies.sweep import SweepResult, SweepSpec, run_sweep
from piezojax.studies.tune import Tuner, TuneResult, TuneSpec, draw_set, tune
from piezojax.studies.tune import random_search as random_gain_search

__version__ = "0.1.0"

__all__ = [
    "AttackSpec",
    "Auto",
    "CONTROLLER_KINDS",
    "CompareSpec",
    "CompositeDisturbance",
    "Constant",
    "ControllerGains",
    "CreepPlantParams",
    "DISPLACEMENT",
    "DisturbanceFamily",
    "Draw",
    "FORCE",
    "FitError",
    "FitOptions",
    "FitResult",
    "ForceCoefficients",
    "ForwardSensitivity",
    "GainMap",
    "GeneralizedPlantParams",
    "HYSTERESIS_MODELS",
    "InfeasibleObserverError",
    "KnotDisturbance",
    "LoopCarry",
    "LoopParams",
    "Model",
    "OSCILLATOR",
    "Objective",
    "ObserverGains",
    "PIPlantParams",
    "PaperDisturbance",
    "ParamSpec",
    "PlantParams",
    "PlantUncertainty",
    "Record",
    "Reverse",
    "SIGNAL_NAMES",
    "Scenario",
    "ScenarioDistribution",
    "SignalSum",
    "SimSettings",
    "SimulationDiverged",
    "Squdel",
    "Step",
    "SumOfSines",
    "SweepResult",
    "SweepSpec",
    "Trajectory",
    "TuneResult",
    "TuneSpec",
    "Tuner",
    "TwoPolePlantParams",
    "barrier_ratio",
    "bisect",
    "bouc_wen_rate",
    "check_controller",
    "check_observer",
    "check_plant",
    "compare_models",
    "control_law",
    "draw_batch",
    "draw_set",
    "enable_compile_cache",
    "error_eigenvalues",
    "fit",
    "force_coefficients",
    "force_combinations",
    "force_physical",
    "gradient_attack",
    "init",
    "load_compare_config",
    "load_fit_config",
    "load_record",
    "load_tune_config",
    "noise_sequence",
    "observer_gain",
    "online_metrics",
    "parameter_set",
    "parse_tune_config",
    "predict",
    "prepare",
    "random_gain_search",
    "random_search",
    "run_sweep",
    "saturation",
    "simulate",
    "solve_S",
    "stage_inputs",
    "step",
    "trajectory_metrics",
    "tune",
    "use_small_loops",
    "without_attacker",
]
