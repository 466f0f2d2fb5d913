import json
import math

import can
import numpy as np
import pytest

from sotif.errors import InputError
from sotif.planning.vehicle import STATE_NAMES
from sotif.scenario.record import CanFrame, json_schema
from sotif.sil.dbc import COMMAND_MESSAGE, DEFAULT_DBC, STATE_MESSAGES, PlantMode, VehicleDbc, crc8_sae_j1850

FRAME_SCHEMA = json_schema(CanFrame)

# Half the DBC's resolution of each state entry: the most quantisation can move it.
HALF_STEP = dict(zip(STATE_NAMES, (0.005, 0.0005, 0.00005, 0.00005, 0.005, 0.005)))


@pytest.fixture(scope="module")
def dbc():
    return VehicleDbc()


def test_crc_is_sae_j1850():
    assert crc8_sae_j1850(b"123456789") == 0x4B     # the catalogued check value
    assert crc8_sae_j1850(b"") == 0x00


def test_shipped_dbc_documents_every_signal_at_the_papers_period(dbc):
    assert dbc.period_s == pytest.approx(0.033)
    for name in (COMMAND_MESSAGE,) + STATE_MESSAGES:
        message = dbc.db.get_message_by_name(name)
        assert message.cycle_time == 33 and message.length == 8 and message.comment
        for signal in message.signals:
            assert signal.comment, f"{name}.{signal.name} has no comment"
    assert DEFAULT_DBC.is_file() and "sotif/assets/can" in DEFAULT_DBC.as_posix()


def test_command_round_trip_is_quantised_and_saturated(dbc):
    frame = dbc.decode(dbc.command_frame(-1234.4, 0.012345, counter=17))
    assert frame.valid and frame.counter == 1 and frame.name == COMMAND_MESSAGE
    force, steer = dbc.command_of(frame)
    assert force == -1234 and steer == pytest.approx(0.0123)
    force, steer = dbc.command_of(dbc.decode(dbc.command_frame(-1e6, 2.0, 0)))
    assert force == -20000 and steer == pytest.approx(0.6)     # the actuator's range


def test_state_round_trip_within_half_a_step_and_heading_wrapped(dbc):
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = np.array([rng.uniform(0, 40), rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-3, 3),
                      rng.uniform(-1000, 1000), rng.uniform(-10, 10)])
        frames = {f.name: f for f in map(dbc.decode, dbc.state_frames(x, PlantMode.FOLLOWING, echo=9, counter=4))}
        assert all(f.valid and f.counter == 4 for f in frames.values())
        y, mode, echo = dbc.state_of(frames)
        assert mode == PlantMode.FOLLOWING and echo == 9
        for i, name in enumerate(STATE_NAMES):
            assert abs(y[i] - x[i]) <= HALF_STEP[name] + 1e-9, name
    wrapped = dbc.state_frames([1, 0, 0, 3 * math.pi, 0, 0], PlantMode.HOLDING, 0, 0)
    frames = {f.name: f for f in map(dbc.decode, wrapped)}
    heading = dbc.state_of(frames)[0][3]
    assert abs(heading) <= math.pi + 1e-4 and abs(math.remainder(heading - 3 * math.pi, 2 * math.pi)) < 1e-4


def test_checksum_covers_payload_and_identifier(dbc):
    msg = dbc.command_frame(100.0, 0.01, 3)
    for byte in range(8):
        data = bytearray(msg.data)
        data[byte] ^= 0x10
        assert not dbc.decode(can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)).valid
    assert not dbc.decode(dbc.reseal(msg, corrupt=True)).valid
    moved = dbc.reseal(msg, counter=11)
    assert dbc.decode(moved).valid and dbc.decode(moved).counter == 11
    # The same payload under another interface identifier fails: the identifier is in the CRC.
    pose_id = dbc.db.get_message_by_name("SOTIF_VehiclePose").frame_id
    assert not dbc.decode(can.Message(arbitration_id=pose_id, data=msg.data, is_extended_id=False)).valid
    assert dbc.decode(can.Message(arbitration_id=0x7FF, data=msg.data, is_extended_id=False)) is None


def test_frame_record_is_json_ready(dbc):
    msg = dbc.command_frame(250.0, -0.02, 5)
    msg.timestamp = 12.5
    record = dbc.record(msg, "tx", period=7)
    assert json.loads(json.dumps(record)) == record
    assert set(record) == set(FRAME_SCHEMA["properties"])
    assert record["id"] == 0x100 and record["data"] == bytes(msg.data).hex() and record["direction"] == "tx"
    assert record["signals"]["ForceRequest"] == 250 and record["checksum_ok"] and record["period"] == 7
    other = dbc.record(can.Message(arbitration_id=0x123, data=b"\x01"), "rx", 0)
    assert other["name"] is None and other["signals"] == {} and other["checksum_ok"] is None


def _write(tmp_path, text: str):
    path = tmp_path / "vehicle.dbc"
    path.write_text(text)
    return path


def _one_line_naming(exc, path) -> None:
    assert str(path) in str(exc) and "\n" not in str(exc)


@pytest.mark.parametrize("edit, expected", [
    (lambda t: t.replace("BO_ 514 SOTIF_VehicleStatus", "BO_ 514 SOTIF_Other"),
     "defines no message SOTIF_VehicleStatus"),
    (lambda t: t.replace("SG_ YawRate ", "SG_ Yaw ").replace("SG_ 512 YawRate", "SG_ 512 Yaw"),
     "message SOTIF_VehicleMotion has no signal YawRate"),
    (lambda t: t.replace("SG_ Counter : 48|4@1+ (1,0) [0|15] \"\" Plant",
                         "SG_ Counter : 48|3@1+ (1,0) [0|7] \"\" Plant"),
     "SOTIF_Actuation.Counter must be an unsigned 4-bit integer"),
    (lambda t: t.replace('BA_ "GenMsgCycleTime" BO_ 256 33;', 'BA_ "GenMsgCycleTime" BO_ 256 20;'),
     "must share one GenMsgCycleTime"),
    (lambda t: t.replace("BO_ 256 SOTIF_Actuation: 8 Planner", "BO_ 256 SOTIF_Actuation 8 Planner"),
     "not a readable DBC"),
])
def test_a_dbc_without_the_interface_is_bad_input(tmp_path, edit, expected):
    path = _write(tmp_path, edit(DEFAULT_DBC.read_text()))
    with pytest.raises(InputError, match=expected) as info:
        VehicleDbc(path)
    _one_line_naming(info.value, path)


def test_missing_dbc_and_a_period_the_loop_does_not_use(tmp_path):
    with pytest.raises(InputError, match="no such DBC file") as info:
        VehicleDbc(tmp_path / "absent.dbc")
    _one_line_naming(info.value, tmp_path / "absent.dbc")
    path = _write(tmp_path, DEFAULT_DBC.read_text().replace("BO_ 256 33;", "BO_ 256 20;")
                  .replace("BO_ 512 33;", "BO_ 512 20;").replace("BO_ 513 33;", "BO_ 513 20;")
                  .replace("BO_ 514 33;", "BO_ 514 20;"))
    dbc = VehicleDbc(path)
    assert dbc.period_s == pytest.approx(0.020)
    with pytest.raises(InputError, match="GenMsgCycleTime is 20 ms but the loop's period is 33 ms") as info:
        dbc.check_period(0.033)
    _one_line_naming(info.value, path)


def test_another_layout_of_the_same_signals_works(tmp_path):
    # Identifiers and resolution are the DBC's to choose; the code only needs the names.
    text = DEFAULT_DBC.read_text().replace("BO_ 256 ", "BO_ 288 ").replace("SG_ 256 ", "SG_ 288 ") \
        .replace("BO_ 256 33;", "BO_ 288 33;") \
        .replace('SG_ PositionX : 0|24@1- (0.01,0)', 'SG_ PositionX : 0|24@1- (0.02,0)')
    dbc = VehicleDbc(_write(tmp_path, text))
    assert dbc.command_id == 288
    frames = {f.name: f for f in map(dbc.decode, dbc.state_frames([1, 0, 0, 0, 100.013, 0], PlantMode.FOLLOWING, 0, 0))}
    assert dbc.state_of(frames)[0][4] == pytest.approx(100.02)
