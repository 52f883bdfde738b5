"""piezojax: a differentiable JAX simulator of a piezoelectric actuator with Bouc-Wen hysteresis
pressing on a deformable object, under a nonlinear observer and a barrier-Lyapunov saturated force
controller (Flores & Rakotondrabe, IEEE L-CSS 2023). The public API is listed in ``__all__``."""

from piezojax._xla.flags import use_small_loops
from piezojax.models.bouc_wen import bouc_wen_rate
from piezojax.models.controllers import (
    CONTROLLER_KINDS,
    ControllerGains,
    check_controller,
    control_law,
)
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
    PlantParams,
    check_plant,
    force_coefficients,
    parameter_set,
)
from piezojax.models.signals import Constant, PaperDisturbance, SignalSum, Squdel, Step, SumOfSines
from piezojax.sim.loop import (
    SIGNAL_NAMES,
    LoopCarry,
    LoopParams,
    Scenario,
    SimSettings,
    SimulationDiverged,
    Trajectory,
    init,
    prepare,
    simulate,
    stage_inputs,
    step,
)
from piezojax.sim.metrics import trajectory_metrics

__version__ = "0.1.0"

__all__ = [
    "CONTROLLER_KINDS",
    "SIGNAL_NAMES",
    "Constant",
    "ControllerGains",
    "ForceCoefficients",
    "InfeasibleObserverError",
    "LoopCarry",
    "LoopParams",
    "ObserverGains",
    "PaperDisturbance",
    "PlantParams",
    "Scenario",
    "SignalSum",
    "SimSettings",
    "SimulationDiverged",
    "Squdel",
    "Step",
    "SumOfSines",
    "Trajectory",
    "barrier_ratio",
    "bouc_wen_rate",
    "check_controller",
    "check_observer",
    "check_plant",
    "control_law",
    "error_eigenvalues",
    "force_coefficients",
    "init",
    "observer_gain",
    "parameter_set",
    "prepare",
    "saturation",
    "simulate",
    "solve_S",
    "stage_inputs",
    "step",
    "trajectory_metrics",
    "use_small_loops",
]

# Identification (issue 3): the generic engine, the three models, records and fit configs.
from piezojax.config.fit import load_fit_config  # noqa: E402
from piezojax.identify.engine import (  # noqa: E402
    FitError,
    FitOptions,
    FitResult,
    Model,
    ParamSpec,
    Record,
    fit,
    predict,
)
from piezojax.identify.models import (  # noqa: E402
    DISPLACEMENT,
    FORCE,
    OSCILLATOR,
    force_combinations,
    force_physical,
)
from piezojax.identify.records import load_record  # noqa: E402

__all__ += [
    "DISPLACEMENT", "FORCE", "OSCILLATOR", "FitError", "FitOptions", "FitResult", "Model",
    "ParamSpec", "Record", "fit", "force_combinations", "force_physical", "load_fit_config",
    "load_record", "predict",
]  # fmt: skip

# Sweeps, scenario families and the worst-case disturbance search (issue 5).
from piezojax.sim.online import online_metrics  # noqa: E402
from piezojax.studies.attack import (  # noqa: E402
    AttackSpec,
    KnotDisturbance,
    bisect,
    gradient_attack,
    random_search,
)
from piezojax.studies.scenarios import (  # noqa: E402
    CompositeDisturbance,
    DisturbanceFamily,
    Draw,
    PlantUncertainty,
    ScenarioDistribution,
    draw_batch,
    noise_sequence,
)
from piezojax.studies.sweep import SweepResult, SweepSpec, run_sweep  # noqa: E402

__all__ += [
    "AttackSpec", "CompositeDisturbance", "DisturbanceFamily", "Draw", "KnotDisturbance",
    "PlantUncertainty", "ScenarioDistribution", "SweepResult", "SweepSpec", "bisect",
    "draw_batch", "gradient_attack", "noise_sequence", "online_metrics", "random_search",
    "run_sweep",
]  # fmt: skip

from piezojax.studies.tune import (  # noqa: E402
    GainMap,
    Objective,
    Tuner,
    TuneResult,
    TuneSpec,
    draw_set,
    load_tune_config,
    parse_tune_config,
    tune,
)
from piezojax.studies.tune import random_search as random_gain_search  # noqa: E402

__all__ += [
    "GainMap", "Objective", "TuneResult", "TuneSpec", "Tuner", "draw_set", "load_tune_config",
    "parse_tune_config", "random_gain_search", "tune",
]  # fmt: skip

from piezojax.identify.compare import CompareSpec, compare_models, load_compare_config  # noqa: E402
from piezojax.identify.hysteresis import HYSTERESIS_MODELS  # noqa: E402
from piezojax.models.params import GeneralizedPlantParams  # noqa: E402

__all__ += ["CompareSpec", "GeneralizedPlantParams", "HYSTERESIS_MODELS", "compare_models",
            "load_compare_config"]  # fmt: skip

from piezojax.models.drive_plants import CreepPlantParams, PIPlantParams, TwoPolePlantParams  # noqa: E402

__all__ += ["CreepPlantParams", "PIPlantParams", "TwoPolePlantParams"]
