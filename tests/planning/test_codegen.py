"""The MPC's compiled functions (sotif.planning.codegen): the same plans as the interpreted ones,
a cache that rebuilds what it cannot use, and the interpreted path where there is no compiler.

Each test compiles into a cache folder of its own (tests/conftest.py switches compiling off for
every other test), and only short horizons, so that each build takes a few seconds.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from sotif.errors import InputError
from sotif.planning import codegen
from sotif.planning.mpc import MPCConfig, MPCProblem
from sotif.planning.planner import PLANNERS
from sotif.planning.vehicle import VehicleModel
from sotif.scenario.closed_loop import make_problem, run_case
from sotif.scenario.registry import build_scenario

needs_cc = pytest.mark.skipif(codegen.compiler() is None, reason="needs a C compiler (cc or $CC)")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SOTIF_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("SOTIF_MPC_COMPILE", "auto")
    return tmp_path / "mpc"


TINY = MPCConfig(horizon=3, control_horizon=2)   # a library that compiles in about a second


def _compiled(config: MPCConfig = TINY, n_objects: int = 1) -> codegen.Compiled:
    """A fresh handle on the compiled form of a problem's functions (none loaded in this process)."""
    c = MPCProblem(VehicleModel(), config).functions(n_objects).built.compiled
    return codegen.Compiled(c.interpreted, c.fingerprint, c.probe, c.recipe)


def _agrees(compiled: codegen.Compiled) -> bool:
    probe = [ca.DM(a) for a in compiled.probe]
    return all(np.array_equal(np.asarray(a), np.asarray(b))
               for fn in compiled.interpreted
               for a, b in zip(fn.call(probe), compiled.functions[fn.name()].call(probe)))


@needs_cc
def test_compiled_and_interpreted_give_the_same_plans(cache, monkeypatch):
    # A short run of case 4 (PUADM holds d_req: clearance, stop and corridor rows), both planners.
    world = build_scenario("sanitation-worker", {"duration": 1.0})
    config = MPCConfig(horizon=8, control_horizon=4)
    records = {}
    for mode, code in (("off", "interpreted"), ("auto", "compiled")):
        monkeypatch.setenv("SOTIF_MPC_COMPILE", mode)
        problem = make_problem(world, config)
        assert [problem.prepare(n, wait=True) for n in (0, 1)] == [code, code]
        records[mode] = run_case(world, 4, PLANNERS, "realtime", None, problem)
        assert set(problem.codes().values()) == {code}
    for name in PLANNERS:
        off, auto = records["off"][name], records["auto"][name]
        assert len(off) == len(auto) > 20
        np.testing.assert_allclose(auto.states, off.states, rtol=0, atol=1e-9)
        np.testing.assert_allclose(auto.commands, off.commands, rtol=0, atol=1e-9)
        np.testing.assert_allclose(auto.plan_values("cost"), off.plan_values("cost"), rtol=1e-12, atol=0)


@needs_cc
def test_a_missing_library_is_built_and_then_found(cache):
    first = _compiled()
    assert first.code == "interpreted" and first.poll(wait=True) is not None
    assert first.code == "compiled" and _agrees(first)
    built = first.library.path.stat().st_mtime_ns
    again = _compiled()
    assert again.library.path == first.library.path
    assert again.poll() is not None and _agrees(again)   # loaded from the cache
    assert again.library.path.stat().st_mtime_ns == built   # nothing built again


@needs_cc
def test_without_wait_the_build_runs_in_the_background(cache):
    compiled = _compiled()
    assert compiled.poll() is None and compiled.code == "interpreted"
    # The build child holds the machine's compile lock until it is done.
    with open(cache / "compile.lock") as lock:
        codegen.fcntl.flock(lock, codegen.fcntl.LOCK_EX)
    compiled._next_poll = 0.0   # the next look, without waiting POLL_S
    assert compiled.poll() is not None and compiled.code == "compiled"


@needs_cc
def test_a_corrupt_library_is_removed_and_rebuilt(cache):
    compiled = _compiled()
    assert compiled.library.build(compiled.recipe, wait=True)
    compiled.library.path.write_bytes(b"not a shared library")
    assert compiled.poll(wait=True) is not None and _agrees(compiled)
    assert compiled.library.path.read_bytes()[:4] == b"\x7fELF"


@needs_cc
@pytest.mark.parametrize("other", [MPCConfig(horizon=3, control_horizon=2, q_lateral=2.0),
                                   MPCConfig(horizon=4, control_horizon=2)], ids=["weights", "sizes"])
def test_a_library_that_computes_something_else_is_rebuilt(cache, other):
    # Found under this problem's name but built for another (stale code under the same fingerprint).
    stale = _compiled(other)
    assert stale.library.build(stale.recipe, wait=True)
    fresh = _compiled()
    fresh.library.path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(stale.library.path, fresh.library.path)
    assert fresh.poll(wait=True) is not None and _agrees(fresh)


def test_no_compiler_leaves_the_interpreted_functions_serving(cache, monkeypatch):
    monkeypatch.setenv("CC", str(cache / "no-such-cc"))
    assert codegen.compiler() is None
    compiled = _compiled()
    assert compiled.poll(wait=True) is None and compiled.code == "interpreted"
    assert compiled.why == "no C compiler" and not cache.exists()
    # A planner on such a problem plans as ever.
    world = build_scenario("sanitation-worker", {"duration": 0.3})
    problem = make_problem(world, MPCConfig(horizon=8, control_horizon=4))
    records = run_case(world, 4, PLANNERS, "realtime", None, problem)
    assert set(problem.codes().values()) == {"interpreted"}
    assert all(r.fallback_steps == 0 for r in records.values())


@needs_cc
def test_a_cache_that_cannot_be_written_leaves_the_interpreted_functions_serving(cache, monkeypatch):
    blocked = cache.parent / "a-file"
    blocked.write_text("not a folder")
    monkeypatch.setenv("SOTIF_CACHE_DIR", str(blocked))
    compiled = _compiled()
    assert compiled.poll(wait=True) is None and compiled.code == "interpreted"
    assert compiled.why.startswith("the cache: ")


@needs_cc
def test_a_compiler_error_is_recorded_and_not_retried(cache, monkeypatch):
    monkeypatch.setenv("CC", "false")    # runs, and fails
    compiled = _compiled()
    assert compiled.poll(wait=True) is None and compiled.code == "interpreted"
    assert "the build failed" in compiled.why
    failed = next(cache.glob("*.failed"))
    assert "false" in failed.read_text()
    again = _compiled()
    assert again.poll(wait=True) is None and "the build failed" in again.why
    assert {p.name for p in cache.iterdir()} == {"compile.lock", failed.name}   # no leftovers


@needs_cc
def test_a_recipe_that_raises_is_recorded_as_a_failed_build(cache):
    good = _compiled()
    broken = codegen.Compiled(good.interpreted, "broken", good.probe, ("sotif.no_such_module", "f", ()))
    assert broken.poll(wait=True) is None and "the build failed" in broken.why
    assert "ModuleNotFoundError" in next(cache.glob("*.failed")).read_text()


def test_problems_that_differ_only_in_their_object_cap_share_their_functions(cache):
    # The online loop plans with at most 4 objects, the scripted runs with 8: one build serves both.
    capped = MPCProblem(VehicleModel(), replace(TINY, max_objects=4)).functions(1).built
    assert capped is MPCProblem(VehicleModel(), TINY).functions(1).built
    assert capped is not MPCProblem(VehicleModel(), replace(TINY, q_lateral=2.0)).functions(1).built


def test_a_build_keeps_only_the_newest_libraries(cache):
    cache.mkdir(parents=True)
    for i in range(5):
        old = cache / f"{i:032x}.so"
        old.write_bytes(b"")
        os.utime(old, ns=(i * 10**9, i * 10**9))
    codegen.prune(cache, keep=3)
    assert sorted(p.name for p in cache.glob("*.so")) == [f"{i:032x}.so" for i in (2, 3, 4)]


def test_an_unknown_compile_mode_is_an_input_error(monkeypatch):
    monkeypatch.setenv("SOTIF_MPC_COMPILE", "sometimes")
    with pytest.raises(InputError, match="SOTIF_MPC_COMPILE"):
        codegen.mode()
