"""Assembling and running the online loop for a scenario: what ``sotif run`` and ``sotif demo`` do."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Sequence

from sotif.errors import InputError
from sotif.perception.ensemble import Ensemble
from sotif.planning.mpc import MPCConfig
from sotif.planning.planner import PLANNERS, make_planner
from sotif.planning.vehicle import VehiclePlant
from sotif.runtime.faults import Fault, FaultInjector
from sotif.runtime.frames import RecordedFrames, SyntheticFrames
from sotif.runtime.log import RunLog
from sotif.runtime.loop import LoopConfig, OnlineLoop, RunSummary
from sotif.scenario.sanitation import make_problem
from sotif.scenario.world import SanitationWorld
from sotif.synth.camera import Camera, camera_for_fov

SCENARIOS = ("sanitation-worker",)
MAX_PLANNING_OBJECTS = 4   # the nearest relevant objects; each count's solver is built before the run


@dataclass
class RunOptions:
    planner: str = "puadm"
    solver: str = "realtime"
    world: SanitationWorld = field(default_factory=SanitationWorld)
    faults: Sequence[Fault] = ()
    loop: LoopConfig = field(default_factory=LoopConfig)
    mpc: MPCConfig = field(default_factory=lambda: MPCConfig(max_objects=MAX_PLANNING_OBJECTS))
    source: str | None = None          # a video / image folder instead of the synthetic world
    camera_hfov_deg: float = 50.0      # for recorded frames: the camera used for ranging
    camera_height_m: float = 1.5
    progress: bool = True
    config: dict | None = None         # the whole configuration tree (sotif.config), logged with the run


def check_scenario(name: str) -> str:
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r} (expected one of {', '.join(SCENARIOS)})")
    return name


def model_camera(ensemble: Ensemble) -> Camera:
    """The synthetic camera rendered at the first member's input size (no resize before inference)."""
    spec = ensemble.members[0].spec
    return Camera().scaled(spec.width, spec.height)


def run_loop(ensemble: Ensemble, options: RunOptions, log: RunLog | None, topic_prefix: str = "") -> RunSummary:
    if options.planner not in PLANNERS:
        raise InputError(f"unknown planner {options.planner!r} (expected one of {', '.join(PLANNERS)})")
    scenario = options.world.scenario
    problem = make_problem(scenario, options.mpc)
    planner = make_planner(options.planner, options.solver, road=scenario.road, problem=problem,
                           target_speed=scenario.ego_speed, time_budget_s=options.loop.budgets.planning_ms / 1e3)
    planner.prepare(range(options.mpc.max_objects + 1))
    plant = VehiclePlant(problem.model.params, scenario.dt)
    if options.source is not None:
        frames = RecordedFrames(options.source)
        steps = len(frames) or scenario.steps
        first = next(iter(frames.source)).image
        h, w = first.shape[:2] if first is not None else (192, 320)
        camera = camera_for_fov(w, h, options.camera_hfov_deg, mount_height=options.camera_height_m)
        truth = None
    else:
        camera = model_camera(ensemble)
        frames = SyntheticFrames(options.world, camera, options.loop.ranging.camera_ahead_of_cg_m)
        steps = scenario.steps
        truth = frames.truth
    loop = OnlineLoop(ensemble=ensemble, planner=planner, plant=plant, frames=frames, camera=camera,
                      lane_offset=options.world.lane_offset if options.source is None else 0.0,
                      nominal_speed=scenario.ego_speed, dt=scenario.dt, config=options.loop,
                      faults=FaultInjector(options.faults), log=log, topic_prefix=topic_prefix, truth=truth)
    if log is not None:
        log.write(f"{topic_prefix}/run", 0.0, {
            "planner": options.planner, "solver": options.solver, "dt": scenario.dt,
            "scenario": asdict(scenario) if options.source is None else None,
            "postures": [list(p) for p in options.world.postures] if options.source is None else [],
            "source": options.source, "thresholds": list(ensemble.config.thresholds),
            "members": ensemble.member_names, "class_names": list(ensemble.class_names),
            "faults": [asdict(f) for f in options.faults], "config": options.config})
    return loop.run(steps, scenario.initial_state(), progress=options.progress,
                    desc=f"{options.planner} loop")

