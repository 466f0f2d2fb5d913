"""Assembling and running the online loop for a scenario: what ``sotif run`` and ``sotif demo`` do."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

from sotif.errors import InputError
from sotif.perception.ensemble import Ensemble
from sotif.planning.mpc import MPCConfig
from sotif.planning.planner import PLANNERS, make_planner
from sotif.runtime.faults import Fault, FaultInjector
from sotif.runtime.frames import RecordedFrames, SyntheticFrames
from sotif.runtime.log import RunLog
from sotif.runtime.loop import LoopConfig, OnlineLoop, RunSummary
from sotif.runtime.plant import PlantSetup, check_faults, open_plant
from sotif.scenario.base import Scenario
from sotif.scenario.closed_loop import make_problem
from sotif.scenario.record import RunInfo
from sotif.scenario.registry import DEFAULT_SCENARIO, build_scenario
from sotif.sil import InterfaceFault
from sotif.synth.camera import Camera, camera_for_fov
from sotif.synth.triggers import Trigger

MAX_PLANNING_OBJECTS = 4   # the nearest relevant objects; each count's solver is built before the run


@dataclass
class RunOptions:
    planner: str = "puadm"
    solver: str = "realtime"
    scenario: Scenario = field(default_factory=lambda: build_scenario(DEFAULT_SCENARIO))
    triggers: Sequence[Trigger] = ()   # over the whole run, in the synthetic world
    seed: int = 0                      # the synthetic world's (backdrop, noise)
    faults: Sequence[Fault | InterfaceFault] = ()
    plant: PlantSetup = field(default_factory=PlantSetup)
    loop: LoopConfig = field(default_factory=LoopConfig)
    mpc: MPCConfig = field(default_factory=lambda: MPCConfig(max_objects=MAX_PLANNING_OBJECTS))
    source: str | None = None          # a video / image folder instead of the synthetic world
    camera_hfov_deg: float = 50.0      # for recorded frames: the camera used for ranging
    camera_height_m: float = 1.5
    progress: bool = True
    config: dict | None = None         # the whole configuration tree (sotif.config), logged with the run

    def __post_init__(self) -> None:
        check_faults(self.plant, self.faults)


def model_camera(ensemble: Ensemble) -> Camera:
    """The synthetic camera rendered at the first member's input size (no resize before inference)."""
    spec = ensemble.members[0].spec
    return Camera().scaled(spec.width, spec.height)


def run_loop(ensemble: Ensemble, options: RunOptions, log: RunLog | None, topic_prefix: str = "") -> RunSummary:
    if options.planner not in PLANNERS:
        raise InputError(f"unknown planner {options.planner!r} (expected one of {', '.join(PLANNERS)})")
    scenario = options.scenario
    problem = make_problem(scenario, options.mpc)
    # On simulated time a step takes Δt however long the solver needs: no budget to miss.
    budget_s = options.loop.budgets.planning_ms / 1e3 if options.loop.realtime else None
    planner = make_planner(options.planner, options.solver, road=scenario.road, problem=problem,
                           target_speed=scenario.ego_speed, time_budget_s=budget_s)
    planner.prepare(range(options.mpc.max_objects + 1))
    synthetic = options.source is None
    if synthetic:
        camera = model_camera(ensemble)
        frames = SyntheticFrames(scenario, camera, options.loop.ranging.camera_ahead_of_cg_m, options.triggers,
                                 options.seed)
        # Until the outcome is settled (the scenario's run_end), at most max_steps; a set duration's
        # run_end is None and its steps are max_steps.
        steps, ends = scenario.max_steps, scenario.run_end(problem.model.params)
        truth = frames.truth
    else:
        frames = RecordedFrames(options.source)
        steps, ends = len(frames) or scenario.steps, None
        first = next(iter(frames.source)).image
        h, w = first.shape[:2] if first is not None else (192, 320)
        camera = camera_for_fov(w, h, options.camera_hfov_deg, mount_height=options.camera_height_m)
        truth = None
    faults = FaultInjector([f for f in options.faults if isinstance(f, Fault)], realtime=options.loop.realtime)
    with open_plant(options.plant, scenario, options.faults) as plant:
        loop = OnlineLoop(ensemble=faults.ensemble(ensemble), planner=faults.planner(planner), plant=plant,
                          frames=frames, camera=camera,
                          nominal_speed=scenario.ego_speed, dt=scenario.dt, config=options.loop,
                          faults=faults, log=log, topic_prefix=topic_prefix, truth=truth)
        if log is not None:
            log.write_info(topic_prefix, RunInfo(
                options.planner, options.solver, scenario.dt, scenario.name if synthetic else None,
                scenario.params() if synthetic else None, options.source, list(ensemble.config.thresholds),
                list(ensemble.member_names), list(ensemble.class_names), [asdict(f) for f in options.faults],
                options.config))
        return loop.run(steps, scenario.initial_state(), progress=options.progress,
                        desc=f"{options.planner} loop", ends=ends)
