import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import can
import pytest

from sotif.errors import InputError
from sotif.sil import BusConfig, open_bus
from sotif.sil.loopback import INTERFACE, LoopbackBus, channel_dir

REPO = Path(__file__).resolve().parents[2]


def frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False)


def test_every_other_bus_on_the_channel_gets_each_frame(channel):
    buses = [open_bus(channel) for _ in range(3)]
    try:
        buses[0].send(frame(1))
        for bus in buses[1:]:
            got = bus.recv(timeout=2.0)
            assert got.arbitration_id == 0x101 and bytes(got.data) == bytes([1] * 8) and not got.is_extended_id
        assert buses[0].recv(timeout=0.05) is None       # no echo of its own frames by default
        buses[2].shutdown()
        buses[0].send(frame(2))                            # a peer that left is skipped
        assert buses[1].recv(timeout=2.0).arbitration_id == 0x102
    finally:
        for bus in buses:
            bus.shutdown()
    assert not list(channel_dir(channel.channel).glob("*.sock"))


def test_frames_cross_processes_and_a_dead_peer_is_removed(channel):
    """A child process on the channel receives and answers; killed, its socket stops counting."""
    child = textwrap.dedent(f"""
        import can, sys
        from sotif.sil.loopback import LoopbackBus
        bus = LoopbackBus({channel.channel!r})
        print("ready", flush=True)
        msg = bus.recv(timeout=10)
        bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data, is_extended_id=True))
        sys.stdin.read()
    """)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    bus = LoopbackBus(channel.channel)
    proc = subprocess.Popen([sys.executable, "-c", child], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        bus.send(frame(3))
        reply = bus.recv(timeout=10)
        assert reply.arbitration_id == 0x104 and reply.is_extended_id and bytes(reply.data) == bytes([3] * 8)
        proc.kill()
        proc.wait(timeout=10)
        assert len(list(bus.dir.glob("*.sock"))) == 2      # the dead child's socket is still there...
        bus.send(frame(4))
        assert len(list(bus.dir.glob("*.sock"))) == 1      # ... until a send finds nobody bound to it
    finally:
        proc.kill()
        proc.wait(timeout=10)
        bus.shutdown()


def test_python_can_finds_the_bus_by_its_entry_point_name(channel, monkeypatch):
    entry = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["entry-points"]["can.interface"]
    module, cls = entry[INTERFACE].split(":")
    assert (module, cls) == ("sotif.sil.loopback", "LoopbackBus")
    # What python-can does with an installed entry point, without reinstalling the package here.
    monkeypatch.setitem(can.interfaces.BACKENDS, INTERFACE, (module, cls))
    monkeypatch.setattr(can.util, "VALID_INTERFACES", can.util.VALID_INTERFACES | {INTERFACE})
    with (can.Bus(interface=INTERFACE, channel=channel.channel) as a,
          can.Bus(interface=INTERFACE, channel=channel.channel) as b):
        assert isinstance(a, LoopbackBus)
        a.send(frame(5))
        assert b.recv(timeout=2.0).arbitration_id == 0x105


def test_a_named_channel_lives_in_the_temporary_folder():
    path = channel_dir("sil-test-name")
    assert path.name == "sil-test-name" and path.parent.name == f"sotif-can-{os.getuid()}"
    with LoopbackBus("sil-test-name") as bus:
        assert bus.dir == path and path.is_dir()


@pytest.mark.parametrize("config, message", [
    (BusConfig("nosuchbus", "x"), "unknown CAN bus type 'nosuchbus'"),
    (BusConfig("socketcan", "vcan-absent9"), "no CAN network interface 'vcan-absent9'"),
    (BusConfig(INTERFACE, "/nonexistent-dir-for-sil/bus"),
     "cannot open CAN bus sotif-loopback:/nonexistent-dir-for-sil/bus"),
    (BusConfig(INTERFACE, ""), "needs a channel"),
])
def test_unknown_bus_or_channel_is_bad_input_on_one_line(config, message):
    with pytest.raises(InputError, match=message) as info:
        open_bus(config)
    assert "\n" not in str(info.value)


def test_default_bus_is_socketcan_only_where_the_machine_has_it():
    config = BusConfig.default()
    has_socketcan = any(Path("/sys/class/net", n).exists() for n in ("vcan0", "can0"))
    assert (config.interface == "socketcan") == has_socketcan


def test_bus_from_user_arguments_fills_in_what_was_left_out(tmp_path):
    assert BusConfig.resolve() == BusConfig.default()
    assert BusConfig.resolve(INTERFACE) == BusConfig(INTERFACE, "sil0")
    assert BusConfig.resolve(channel="sil-somewhere") == BusConfig(INTERFACE, "sil-somewhere")
    # A channel that is a folder is a loopback channel, even where the folder exists.
    assert BusConfig.resolve(channel=str(tmp_path)) == BusConfig(INTERFACE, str(tmp_path))
    with pytest.raises(InputError, match="no CAN network interface"):
        BusConfig("socketcan", str(tmp_path)).check()
    with pytest.raises(InputError, match="CAN bus pcan needs a channel"):
        BusConfig.resolve("pcan")
    with pytest.raises(InputError, match="unknown CAN bus type 'nosuchbus'"):
        BusConfig.resolve("nosuchbus", "x")
