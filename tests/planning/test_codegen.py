"""The MPC's compiled functions (sotif.planning.codegen): the same plans as the interpreted ones,
a cache that rebuilds what it cannot use, and the interpreted path where there is no compiler.

Each test compiles into a cache folder of its own (tests/conftest.py switches compiling off for
every other test), and only small functions or short horizons, so each build takes seconds.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from sotif.errors import InputError
from sotif.planning import codegen
from sotif.planning.mpc import MPCConfig
from sotif.planning.planner import PLANNERS
from sotif.scenario.closed_loop import make_problem, run_case
from sotif.scenario.registry import build_scenario

pytestmark = pytest.mark.skipif(codegen.compiler() is None, reason="needs a C compiler (cc or $CC)")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SOTIF_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("SOTIF_MPC_COMPILE", "auto")
    return tmp_path / "mpc"


def _functions(scale: float = 1.0) -> list[ca.Function]:
    x = ca.SX.sym("x", 3)
    y = ca.sin(x[0]) * ca.exp(x[1]) + ca.log1p(x[2] ** 2) * scale
    return [ca.Function("f", [x], [y, ca.jacobian(y, x)])]


PROBE = [np.array([0.3, -0.2, 1.5])]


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


def test_a_missing_library_is_built_and_then_found(cache):
    first = codegen.Compiled(_functions(), "missing", PROBE)
    assert first.code == "interpreted" and first.poll(wait=True) is not None
    assert first.code == "compiled" and first.library.path.is_file()
    again = codegen.Compiled(_functions(), "missing", PROBE)
    assert again.library.path == first.library.path
    assert again.poll() is not None    # loaded from the cache, nothing built
    out = again.functions["f"](PROBE[0])
    want = _functions()[0](PROBE[0])
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(out, want))


def test_without_wait_the_build_runs_in_the_background(cache):
    compiled = codegen.Compiled(_functions(), "background", PROBE)
    assert compiled.poll() is None and compiled.code == "interpreted"
    # The build child holds the machine's compile lock until it is done.
    with open(cache / "compile.lock") as lock:
        codegen.fcntl.flock(lock, codegen.fcntl.LOCK_EX)
    compiled._next_poll = 0.0   # the next look, without waiting POLL_S
    assert compiled.poll() is not None and compiled.code == "compiled"


def test_a_corrupt_library_is_removed_and_rebuilt(cache):
    compiled = codegen.Compiled(_functions(), "corrupt", PROBE)
    assert compiled.library.build(compiled.interpreted, wait=True)
    compiled.library.path.write_bytes(b"not a shared library")
    assert compiled.poll(wait=True) is not None and compiled.code == "compiled"
    assert compiled.library.path.read_bytes()[:4] == b"\x7fELF"


def test_a_library_that_computes_something_else_is_rebuilt(cache):
    # Built from other code under the same fingerprint: it loads, but differs at the probe.
    stale = codegen.Compiled(_functions(scale=2.0), "stale", PROBE)
    assert stale.library.build(stale.interpreted, wait=True) and stale.library.path.is_file()
    fresh = codegen.Compiled(_functions(), "stale", PROBE)
    assert fresh.library.path == stale.library.path
    assert fresh.poll(wait=True) is not None and fresh.code == "compiled"
    assert np.array_equal(np.asarray(fresh.functions["f"](PROBE[0])[0]),
                          np.asarray(_functions()[0](PROBE[0])[0]))


def test_no_compiler_leaves_the_interpreted_functions_serving(cache, monkeypatch):
    monkeypatch.setenv("CC", str(cache / "no-such-cc"))
    assert codegen.compiler() is None
    compiled = codegen.Compiled(_functions(), "no-cc", PROBE)
    assert compiled.poll(wait=True) is None and compiled.code == "interpreted"
    assert compiled.why == "no C compiler" and not cache.exists()
    # A planner on such a problem plans as ever.
    world = build_scenario("sanitation-worker", {"duration": 0.3})
    problem = make_problem(world, MPCConfig(horizon=8, control_horizon=4))
    records = run_case(world, 4, PLANNERS, "realtime", None, problem)
    assert set(problem.codes().values()) == {"interpreted"}
    assert all(r.fallback_steps == 0 for r in records.values())


def test_a_compiler_error_is_recorded_and_not_retried(cache, monkeypatch):
    monkeypatch.setenv("CC", "false")    # runs, and fails
    compiled = codegen.Compiled(_functions(), "failing", PROBE)
    assert compiled.poll(wait=True) is None and compiled.code == "interpreted"
    assert "the build failed" in compiled.why
    failed = next(cache.glob("*.failed"))
    assert "false" in failed.read_text()
    again = codegen.Compiled(_functions(), "failing", PROBE)
    assert again.poll(wait=True) is None and "the build failed" in again.why
    assert not list(cache.glob("*.so")) and not list(cache.glob(".*"))  # no leftovers


def test_an_unknown_compile_mode_is_an_input_error(monkeypatch):
    monkeypatch.setenv("SOTIF_MPC_COMPILE", "sometimes")
    with pytest.raises(InputError, match="SOTIF_MPC_COMPILE"):
        codegen.mode()
