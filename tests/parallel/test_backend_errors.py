"""The executor seam's bad input, with or without Ray installed."""

import importlib.util
import socket
import time

import pytest

from sotif.cli import main
from sotif.parallel import RAY_CONNECT_TIMEOUT_S, make_executor

HAS_RAY = importlib.util.find_spec("ray") is not None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sweep_args(tmp_path, *extra):
    return ["sweep", "sanitation-worker", "--grid", "case=4", "--out", str(tmp_path / "out"), "--quiet", *extra]


@pytest.mark.skipif(HAS_RAY, reason="checks the message of an install without Ray")
def test_the_ray_backend_without_ray_is_bad_input_naming_the_extra(tmp_path, capsys):
    assert main(sweep_args(tmp_path, "--backend", "ray")) == 2
    err = capsys.readouterr().err
    assert "pip install 'sotif[ray]'" in err and err.count("\n") == 1


@pytest.mark.skipif(not HAS_RAY, reason="the ray backend needs Ray: pip install 'sotif[ray]'")
def test_an_unreachable_ray_address_is_bad_input_within_the_connect_timeout(tmp_path, capsys):
    started = time.monotonic()
    assert main(sweep_args(tmp_path, "--backend", "ray", "--ray-address", f"127.0.0.1:{free_port()}")) == 2
    assert time.monotonic() - started < RAY_CONNECT_TIMEOUT_S + 30   # the import of Ray included
    err = capsys.readouterr().err
    assert "no Ray cluster answers at 127.0.0.1:" in err and err.count("\n") == 1


@pytest.mark.parametrize("args, message", [
    (("--backend", "local", "--workers", "2"), "workers must be 1"),
    (("--backend", "processes", "--ray-address", "auto"), "a Ray address is for the ray backend"),
    (("--backend", "ray", "--ray-address", "nohost"), "expected auto or HOST:PORT") if HAS_RAY else
    (("--backend", "ray"), "pip install 'sotif[ray]'"),
])
def test_backend_settings_that_do_not_go_together_are_one_line_and_exit_2(tmp_path, capsys, args, message):
    assert main(sweep_args(tmp_path, *args)) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_evaluate_takes_the_backend_from_a_config_file(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text('[parallel]\nbackend = "local"\nworkers = 3\n')
    rc = main(["evaluate", "pesotif", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"),
               "--config", str(config), "--quiet"])
    assert rc == 2 and "workers must be 1" in capsys.readouterr().err


def test_a_processes_pool_gets_the_shared_object_once_per_worker():
    outcomes = dict(make_executor("processes", 2).map(divmod, [7, 9], shared=5))
    assert outcomes == {0: (0, 5), 1: (0, 5)}


@pytest.mark.skipif(not HAS_RAY, reason="the ray backend needs Ray: pip install 'sotif[ray]'")
def test_an_unreachable_ray_address_from_the_environment_is_bad_input_naming_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{free_port()}")
    assert main(sweep_args(tmp_path, "--backend", "ray")) == 2
    err = capsys.readouterr().err
    assert "no Ray cluster answers at 127.0.0.1:" in err and "(RAY_ADDRESS)" in err and err.count("\n") == 1, err


@pytest.mark.skipif(not HAS_RAY, reason="the ray backend needs Ray: pip install 'sotif[ray]'")
def test_an_address_where_something_else_listens_is_bad_input_within_twice_the_connect_timeout(tmp_path, capsys):
    with socket.socket() as listener:   # accepts connections, never speaks gRPC
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        address = f"127.0.0.1:{listener.getsockname()[1]}"
        started = time.monotonic()
        assert main(sweep_args(tmp_path, "--backend", "ray", "--ray-address", address)) == 2
        assert time.monotonic() - started < 2 * RAY_CONNECT_TIMEOUT_S + 30   # the import of Ray included
    err = capsys.readouterr().err
    assert "does not speak gRPC" in err and err.count("\n") == 1, err
