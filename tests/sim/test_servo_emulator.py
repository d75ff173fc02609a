"""The servo emulator subprocess, driven by the real dynamixel-sdk and by hand-made raw packets.

Every test starts its own emulator (about 0.2 s) so that no test depends on what another left behind.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from dynamixel_sdk import (
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupBulkWrite,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from lightdome.sim.servos import control_table as ct
from lightdome.sim.servos import packet as pk
from lightdome.sim.servos.control import ControlError
from lightdome.sim.servos.servo import plan_profile
from lightdome.sim.servos.testing import RawPort, spawn_emulator
from tests.conftest import wait_for

IDS = [1, 2, 3, 4]


@pytest.fixture(autouse=True)
def patient_sdk(monkeypatch):
    # The SDK waits 2 x LATENCY_TIMER (16 ms, the USB adapter's latency) + 2 ms for a reply. On the shared
    # 2-core test machine the emulator process is sometimes not scheduled that fast; a longer wait keeps
    # these tests about the protocol, not the scheduler (expected timeouts then cost ~0.1 s each).
    from dynamixel_sdk import port_handler

    monkeypatch.setattr(port_handler, "LATENCY_TIMER", 50)


@pytest.fixture
def short_dir():
    # Unix socket paths are limited to ~108 bytes: pytest's tmp_path can be longer.
    d = Path(tempfile.mkdtemp(prefix="dxl"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def spawn(short_dir):
    """spawn(**settings) -> running emulator; all stop at the end of the test."""
    stack = []

    def _spawn(ids=IDS, name="bus", **settings):
        cm = spawn_emulator(short_dir / name, ids=ids, **settings)
        emu = cm.__enter__()
        stack.append(cm)
        return emu

    yield _spawn
    for cm in reversed(stack):
        cm.__exit__(None, None, None)


@pytest.fixture
def emu(spawn):
    return spawn(time_scale=20)


@pytest.fixture
def sdk(emu):
    port = PortHandler(str(emu.link))
    assert port.openPort()
    yield port, PacketHandler(2.0)
    port.closePort()


@pytest.fixture
def raw(emu):
    with RawPort(emu.link) as port:
        yield port


def ok(result_and_error):
    """Assert an SDK (result, error) pair is a clean success."""
    *_, result, error = result_and_error
    assert result == COMM_SUCCESS, PacketHandler(2.0).getTxRxResult(result)
    assert error == 0, PacketHandler(2.0).getRxPacketError(error)


def signed32(v: int) -> int:
    return v - (1 << 32) if v & 0x80000000 else v


# -- SDK, instruction by instruction --------------------------------------------------------------

def test_ping_every_servo_and_nothing_else(sdk):
    port, ph = sdk
    for sid in IDS:
        model, result, error = ph.ping(port, sid)
        assert (model, result, error) == (ct.MODEL_NUMBER, COMM_SUCCESS, 0)
    assert ph.ping(port, 9)[1] == COMM_RX_TIMEOUT


def test_broadcast_ping_answers_in_id_order(spawn):
    emu = spawn(ids=[4, 2, 7, 1])
    port = PortHandler(str(emu.link))
    assert port.openPort()
    found, result = PacketHandler(2.0).broadcastPing(port)
    port.closePort()
    assert result == COMM_SUCCESS
    assert found == {i: [ct.MODEL_NUMBER, ct.FIRMWARE_VERSION] for i in (1, 2, 4, 7)}
    with RawPort(emu.link) as raw:
        replies = raw.transact(pk.build_instruction(pk.BROADCAST_ID, pk.PING), timeout=1.0, count=4)
    assert [p.id for p in replies] == [1, 2, 4, 7]
    assert all(p.is_status and p.error == 0 and p.data == b"\xfc\x03\x30" for p in replies)


def test_read_and_write_1_2_4_bytes(sdk):
    port, ph = sdk
    ok(ph.write1ByteTxRx(port, 2, ct.ADDR_LED, 1))
    ok(ph.write2ByteTxRx(port, 2, 84, 640))  # Position P Gain
    ok(ph.write4ByteTxRx(port, 2, ct.ADDR_PROFILE_VELOCITY, 123))
    ok(ph.write4ByteTxRx(port, 2, ct.ADDR_HOMING_OFFSET, (-1000) & 0xFFFFFFFF))
    assert ph.read1ByteTxRx(port, 2, ct.ADDR_LED) == (1, COMM_SUCCESS, 0)
    assert ph.read2ByteTxRx(port, 2, 84) == (640, COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 2, ct.ADDR_PROFILE_VELOCITY) == (123, COMM_SUCCESS, 0)
    value, result, _ = ph.read4ByteTxRx(port, 2, ct.ADDR_HOMING_OFFSET)
    assert signed32(value) == -1000
    # Factory defaults of a fresh servo
    assert ph.read2ByteTxRx(port, 3, 0)[0] == 1020
    assert ph.read1ByteTxRx(port, 3, ct.ADDR_RETURN_DELAY)[0] == 250
    assert ph.read1ByteTxRx(port, 3, ct.ADDR_OPERATING_MODE)[0] == 3
    assert ph.read4ByteTxRx(port, 3, ct.ADDR_MAX_POSITION_LIMIT)[0] == 4095
    assert ph.read1ByteTxRx(port, 3, ct.ADDR_SHUTDOWN)[0] == 52
    assert ph.read2ByteTxRx(port, 3, ct.ADDR_PRESENT_INPUT_VOLTAGE)[0] == 120
    # Other servos untouched
    assert ph.read1ByteTxRx(port, 1, ct.ADDR_LED)[0] == 0


def test_sync_write_moves_all_and_sync_read_reads_all(sdk, emu):
    port, ph = sdk
    goals = {1: 1000, 2: 1500, 3: 2500, 4: 3500}
    torque = GroupSyncWrite(port, ph, ct.ADDR_TORQUE_ENABLE, 1)
    for sid in IDS:
        torque.addParam(sid, [1])
    assert torque.txPacket() == COMM_SUCCESS
    goal = GroupSyncWrite(port, ph, ct.ADDR_GOAL_POSITION, 4)
    for sid, g in goals.items():
        goal.addParam(sid, list(g.to_bytes(4, "little")))
    assert goal.txPacket() == COMM_SUCCESS

    reader = GroupSyncRead(port, ph, ct.ADDR_MOVING, 1)
    for sid in IDS:
        reader.addParam(sid)
    assert reader.txRxPacket() == COMM_SUCCESS
    assert any(reader.getData(sid, ct.ADDR_MOVING, 1) for sid in IDS)

    def all_stopped():
        return reader.txRxPacket() == COMM_SUCCESS and not any(
            reader.getData(sid, ct.ADDR_MOVING, 1) for sid in IDS)

    wait_for(all_stopped, timeout=30, what="all servos to stop")
    positions = GroupSyncRead(port, ph, ct.ADDR_PRESENT_POSITION, 4)
    for sid in IDS:
        positions.addParam(sid)
    assert positions.txRxPacket() == COMM_SUCCESS
    assert {sid: positions.getData(sid, ct.ADDR_PRESENT_POSITION, 4) for sid in IDS} == goals
    # A sync read spanning several fields (Present Current .. Present Position)
    span = GroupSyncRead(port, ph, ct.ADDR_PRESENT_CURRENT, 10)
    for sid in IDS:
        span.addParam(sid)
    assert span.txRxPacket() == COMM_SUCCESS
    assert span.getData(4, ct.ADDR_PRESENT_POSITION, 4) == 3500
    assert emu.control.state()["servos"]["3"]["present_position"] == 2500


def test_fast_sync_read_single_packet(sdk, raw):
    port, ph = sdk
    ok(ph.write1ByteTxRx(port, 3, ct.ADDR_TORQUE_ENABLE, 1))
    ok(ph.write4ByteTxRx(port, 3, ct.ADDR_GOAL_POSITION, 2100))
    wait_for(lambda: ph.read1ByteTxRx(port, 3, ct.ADDR_MOVING)[0] == 0, timeout=30, what="servo 3 to stop")
    group = GroupSyncRead(port, ph, ct.ADDR_PRESENT_POSITION, 4)
    for sid in (1, 3, 4):
        group.addParam(sid)
    assert group.fastSyncRead() == COMM_SUCCESS
    assert [group.getData(sid, ct.ADDR_PRESENT_POSITION, 4) for sid in (1, 3, 4)] == [2048, 2100, 2048]

    # Wire layout: one status packet from ID 0xFE: [ERR ID DATA CRC] per servo, the last CRC the packet's;
    # each inner CRC is the running CRC of the packet up to that block.
    raw.send(pk.build_instruction(pk.BROADCAST_ID, pk.FAST_SYNC_READ, bytes([132, 0, 4, 0, 1, 3])))
    reply = raw.read_raw(timeout=0.5, until=7 + 1 + 2 * 8)
    assert reply[:8] == bytes([0xFF, 0xFF, 0xFD, 0x00, 0xFE, 17, 0, 0x55])
    block1, block2 = reply[8:16], reply[16:24]
    assert block1[:6] == bytes([0, 1]) + (2048).to_bytes(4, "little")
    assert block1[6:] == pk.crc16(reply[:14]).to_bytes(2, "little")
    assert block2[:6] == bytes([0, 3]) + (2100).to_bytes(4, "little")
    assert block2[6:] == pk.crc16(reply[:22]).to_bytes(2, "little")


def test_bulk_write_and_bulk_read_different_items(sdk):
    port, ph = sdk
    writer = GroupBulkWrite(port, ph)
    writer.addParam(1, ct.ADDR_LED, 1, [1])
    writer.addParam(2, ct.ADDR_PROFILE_VELOCITY, 4, list((77).to_bytes(4, "little")))
    writer.addParam(3, 84, 2, list((555).to_bytes(2, "little")))
    assert writer.txPacket() == COMM_SUCCESS
    reader = GroupBulkRead(port, ph)
    reader.addParam(1, ct.ADDR_LED, 1)
    reader.addParam(2, ct.ADDR_PROFILE_VELOCITY, 4)
    reader.addParam(3, 84, 2)
    reader.addParam(4, ct.ADDR_PRESENT_POSITION, 4)
    assert reader.txRxPacket() == COMM_SUCCESS
    assert reader.getData(1, ct.ADDR_LED, 1) == 1
    assert reader.getData(2, ct.ADDR_PROFILE_VELOCITY, 4) == 77
    assert reader.getData(3, 84, 2) == 555
    assert reader.getData(4, ct.ADDR_PRESENT_POSITION, 4) == 2048
    # Fast bulk read: the same items in one status packet
    fast = GroupBulkRead(port, ph)
    fast.addParam(2, ct.ADDR_PROFILE_VELOCITY, 4)
    fast.addParam(3, 84, 2)
    assert fast.fastBulkRead() == COMM_SUCCESS
    assert (fast.getData(2, ct.ADDR_PROFILE_VELOCITY, 4), fast.getData(3, 84, 2)) == (77, 555)


def test_reg_write_waits_for_action(sdk, raw):
    port, ph = sdk
    ok(ph.write1ByteTxRx(port, 1, ct.ADDR_TORQUE_ENABLE, 1))
    ok(ph.regWriteTxRx(port, 1, ct.ADDR_GOAL_POSITION, 4, list((2600).to_bytes(4, "little"))))
    assert ph.read1ByteTxRx(port, 1, ct.ADDR_REGISTERED_INSTRUCTION)[0] == 1
    assert ph.read4ByteTxRx(port, 1, ct.ADDR_GOAL_POSITION)[0] == 2048  # not yet applied
    assert ph.action(port, pk.BROADCAST_ID) == COMM_SUCCESS
    wait_for(lambda: ph.read4ByteTxRx(port, 1, ct.ADDR_PRESENT_POSITION)[0] == 2600, timeout=30,
             what="servo 1 to reach the registered goal")
    assert ph.read1ByteTxRx(port, 1, ct.ADDR_REGISTERED_INSTRUCTION)[0] == 0
    # ACTION with nothing registered: instruction error (the SDK does not read ACTION's reply)
    (reply,) = raw.transact(pk.build_instruction(1, pk.ACTION))
    assert reply.error == pk.ERR_INSTRUCTION


def test_factory_reset_options(spawn):
    emu = spawn(ids=[5])
    port = PortHandler(str(emu.link))
    assert port.openPort()
    ph = PacketHandler(2.0)
    ok(ph.write1ByteTxRx(port, 5, ct.ADDR_RETURN_DELAY, 10))
    ok(ph.factoryReset(port, 5, 0x02))  # all but ID and baud
    assert ph.read1ByteTxRx(port, 5, ct.ADDR_RETURN_DELAY)[0] == 250
    ok(ph.write1ByteTxRx(port, 5, ct.ADDR_RETURN_DELAY, 10))
    ok(ph.factoryReset(port, 5, 0x01))  # all but ID: baud back to 57600
    assert ph.ping(port, 5)[1] == COMM_RX_TIMEOUT  # we are still at 1 Mbps
    port.setBaudRate(57600)
    assert ph.read1ByteTxRx(port, 5, ct.ADDR_RETURN_DELAY) == (250, COMM_SUCCESS, 0)
    ok(ph.factoryReset(port, 5, 0xFF))  # everything: ID 1
    assert ph.ping(port, 5)[1] == COMM_RX_TIMEOUT
    assert ph.ping(port, 1)[:2] == (ct.MODEL_NUMBER, COMM_SUCCESS)
    port.closePort()


def test_overload_latches_alert_torque_off_until_reboot(sdk, emu):
    port, ph = sdk
    ok(ph.write1ByteTxRx(port, 2, ct.ADDR_TORQUE_ENABLE, 1))
    emu.control.inject(2, "overload")
    value, result, error = ph.read1ByteTxRx(port, 2, ct.ADDR_HARDWARE_ERROR_STATUS)
    assert (value, result) == (ct.HW_OVERLOAD, COMM_SUCCESS)
    assert error & pk.ALERT_BIT and error & 0x7F == 0
    assert ph.read1ByteTxRx(port, 2, ct.ADDR_TORQUE_ENABLE)[0] == 0
    # Torque cannot come back while the error is latched; other servos are fine.
    ph.write1ByteTxRx(port, 2, ct.ADDR_TORQUE_ENABLE, 1)
    assert ph.read1ByteTxRx(port, 2, ct.ADDR_TORQUE_ENABLE)[0] == 0
    assert ph.read1ByteTxRx(port, 1, ct.ADDR_HARDWARE_ERROR_STATUS) == (0, COMM_SUCCESS, 0)
    emu.control.clear_faults()  # not a reboot: the error stays
    assert emu.control.servo(2)["hardware_error"] == ct.HW_OVERLOAD
    result, error = ph.reboot(port, 2)  # answered before the restart: still with the alert bit
    assert (result, error) == (COMM_SUCCESS, pk.ALERT_BIT)
    assert ph.read1ByteTxRx(port, 2, ct.ADDR_HARDWARE_ERROR_STATUS) == (0, COMM_SUCCESS, 0)
    ok(ph.write1ByteTxRx(port, 2, ct.ADDR_TORQUE_ENABLE, 1))
    ok(ph.write4ByteTxRx(port, 2, ct.ADDR_GOAL_POSITION, 2200))
    wait_for(lambda: ph.read4ByteTxRx(port, 2, ct.ADDR_PRESENT_POSITION)[0] == 2200, timeout=30,
             what="servo 2 to move after reboot")


def test_overload_at_position_stops_the_move_there(sdk, emu):
    port, ph = sdk
    emu.control.inject(1, "overload", at_position=2500)
    ok(ph.write1ByteTxRx(port, 1, ct.ADDR_TORQUE_ENABLE, 1))
    ok(ph.write4ByteTxRx(port, 1, ct.ADDR_PROFILE_VELOCITY, 200))
    ok(ph.write4ByteTxRx(port, 1, ct.ADDR_GOAL_POSITION, 3000))
    wait_for(lambda: ph.read1ByteTxRx(port, 1, ct.ADDR_HARDWARE_ERROR_STATUS)[0] == ct.HW_OVERLOAD,
             timeout=30, what="the overload at position 2500")
    s = emu.control.servo(1)
    assert abs(s["present_position"] - 2500) <= 1
    assert s["torque_enable"] == 0 and s["moving"] == 0
    assert s["hardware_error_names"] == ["overload error"]


def test_overheat_at_time(sdk, emu):
    port, ph = sdk
    emu.control.inject(4, "overheat", at_time=2.0)  # virtual seconds: 0.1 s at time_scale 20
    wait_for(lambda: ph.read1ByteTxRx(port, 4, ct.ADDR_HARDWARE_ERROR_STATUS)[0] == ct.HW_OVERHEATING,
             timeout=30, what="the overheat")
    temperature = ph.read1ByteTxRx(port, 4, ct.ADDR_PRESENT_TEMPERATURE)[0]
    assert temperature > ph.read1ByteTxRx(port, 4, ct.ADDR_TEMPERATURE_LIMIT)[0]


def test_stuck_servo_does_not_move_until_released(sdk, emu):
    port, ph = sdk
    emu.control.set_faults(stuck={3: True})
    ok(ph.write1ByteTxRx(port, 3, ct.ADDR_TORQUE_ENABLE, 1))
    ok(ph.write4ByteTxRx(port, 3, ct.ADDR_GOAL_POSITION, 3000))
    time.sleep(0.3)  # 6 virtual seconds: far longer than the move
    assert ph.read4ByteTxRx(port, 3, ct.ADDR_PRESENT_POSITION)[0] == 2048
    assert ph.read1ByteTxRx(port, 3, ct.ADDR_MOVING)[0] == 1
    assert emu.control.servo(3)["present_current"] > 100  # pushing against the block
    emu.control.clear_faults()
    wait_for(lambda: ph.read4ByteTxRx(port, 3, ct.ADDR_PRESENT_POSITION)[0] == 3000, timeout=30,
             what="servo 3 to move once released")


def test_motion_follows_the_emanual_profile(spawn):
    emu = spawn(ids=[1], time_scale=10)
    port = PortHandler(str(emu.link))
    assert port.openPort()
    ph = PacketHandler(2.0)
    v, a, start, goal = 100, 20, 2048, 3000
    ok(ph.write4ByteTxRx(port, 1, ct.ADDR_PROFILE_VELOCITY, v))
    ok(ph.write4ByteTxRx(port, 1, ct.ADDR_PROFILE_ACCELERATION, a))
    ok(ph.write1ByteTxRx(port, 1, ct.ADDR_TORQUE_ENABLE, 1))
    ok(ph.write4ByteTxRx(port, 1, ct.ADDR_GOAL_POSITION, goal))
    samples = []  # (virtual time, moving, position) from the emulator's own clock
    while True:
        s = emu.control.state()
        servo = s["servos"]["1"]
        samples.append((s["time"], servo["moving"], servo["present_position"]))
        if not servo["moving"]:
            break
        assert s["time"] < 60, "the move never finished"
        time.sleep(0.01)
    port.closePort()
    move = servo["last_move"]
    t1, t2 = 64 * v / a, 64 * (goal - start) / v  # ms, e-Manual
    assert move["accel_s"] == pytest.approx(t1 / 1000)
    assert move["duration_s"] == pytest.approx((t1 + t2) / 1000)
    assert move["kind"] == 3 and servo["moving_status"] & 0x30 == 0x30  # trapezoidal
    end = move["start_time"] + move["duration_s"]
    assert any(m for _, m, _ in samples), "Moving was never seen as 1"
    for t, moving, pos in samples:  # Moving is 1 exactly while the modelled profile runs
        if t < end - 1e-3:  # (in its last instants the profile is within half a tick: it reads the goal)
            assert moving == 1 and start <= pos <= goal
        else:
            assert moving == 0 and pos == goal
    positions = [p for *_, p in samples]
    assert positions == sorted(positions)


def test_drop_rate_is_observed(spawn):
    emu = spawn(ids=[1], drop_rate=0.3, seed=7, time_scale=0)
    port = PortHandler(str(emu.link))
    assert port.openPort()
    ph = PacketHandler(2.0)
    n = 60
    failures = sum(ph.ping(port, 1)[1] != COMM_SUCCESS for _ in range(n))
    port.closePort()
    stats = emu.control.state()["stats"]
    assert stats["dropped"] == failures
    assert 0.1 * n <= failures <= 0.5 * n


def test_corrupted_replies_are_rejected_by_the_sdk(spawn):
    emu = spawn(ids=[1], time_scale=0)
    emu.control.set_faults(corrupt_rate=1.0)
    port = PortHandler(str(emu.link))
    assert port.openPort()
    ph = PacketHandler(2.0)
    bad = sum(ph.read4ByteTxRx(port, 1, ct.ADDR_PRESENT_POSITION)[1] != COMM_SUCCESS for _ in range(10))
    emu.control.clear_faults()
    assert ph.read4ByteTxRx(port, 1, ct.ADDR_PRESENT_POSITION) == (2048, COMM_SUCCESS, 0)
    port.closePort()
    # A flipped byte the SDK cannot notice (none: the CRC covers every byte) would leave bad < 10.
    assert bad == 10
    assert emu.control.state()["stats"]["corrupted"] >= 10


def test_latency_delays_replies(sdk, emu):
    port, ph = sdk
    emu.control.set_faults(latency_ms=25)
    t = time.perf_counter()
    for _ in range(2):
        ok(ph.read1ByteTxRx(port, 1, ct.ADDR_LED))
    assert time.perf_counter() - t >= 2 * 0.025  # lower bound only: the delay is a sleep
    assert emu.control.state()["faults"]["latency_ms"] == 25


def test_indirect_addresses_route_writes_and_reads(sdk):
    # As dynamixel-sdk's indirect_address example: Goal Position and Present Position through Indirect Data.
    port, ph = sdk
    for i in range(4):
        ok(ph.write2ByteTxRx(port, 2, 168 + 2 * i, ct.ADDR_GOAL_POSITION + i))  # Indirect Address 1..4
        ok(ph.write2ByteTxRx(port, 2, 176 + 2 * i, ct.ADDR_PRESENT_POSITION + i))  # 5..8
    ok(ph.write1ByteTxRx(port, 2, ct.ADDR_TORQUE_ENABLE, 1))
    ok(ph.write4ByteTxRx(port, 2, 224, 2900))  # Indirect Data 1..4 -> Goal Position: the servo moves
    wait_for(lambda: ph.read4ByteTxRx(port, 2, 228)[0] == 2900, timeout=30, what="the indirect move")
    assert ph.read4ByteTxRx(port, 2, ct.ADDR_GOAL_POSITION)[0] == 2900
    assert ph.write2ByteTxRx(port, 2, 224, 5)[1] == pk.ERR_DATA_LENGTH  # half of Goal Position
    assert ph.write4ByteTxRx(port, 2, 228, 5)[1] == pk.ERR_ACCESS  # -> Present Position, read-only


def test_clear_multi_turn_in_extended_position_mode(sdk):
    port, ph = sdk
    ok(ph.write1ByteTxRx(port, 1, ct.ADDR_OPERATING_MODE, ct.MODE_EXTENDED_POSITION))
    ok(ph.write1ByteTxRx(port, 1, ct.ADDR_TORQUE_ENABLE, 1))
    ok(ph.write4ByteTxRx(port, 1, ct.ADDR_GOAL_POSITION, 5000))  # beyond one turn: allowed here
    wait_for(lambda: ph.read1ByteTxRx(port, 1, ct.ADDR_MOVING)[0] == 0, timeout=30, what="the move")
    assert ph.read4ByteTxRx(port, 1, ct.ADDR_PRESENT_POSITION)[0] == 5000
    ok(ph.clearMultiTurn(port, 1))
    assert ph.read4ByteTxRx(port, 1, ct.ADDR_PRESENT_POSITION)[0] == 5000 - 4096


def test_id_change_takes_effect(sdk, emu):
    port, ph = sdk
    ok(ph.write1ByteTxRx(port, 4, ct.ADDR_ID, 10))  # answered by the old ID
    assert ph.ping(port, 4)[1] == COMM_RX_TIMEOUT
    assert ph.ping(port, 10)[:2] == (ct.MODEL_NUMBER, COMM_SUCCESS)
    assert "10" in emu.control.state()["servos"]


def test_baud_change_takes_effect_after_the_reply(sdk):
    port, ph = sdk
    ok(ph.write1ByteTxRx(port, 2, ct.ADDR_BAUD_RATE, 4))  # 2 Mbps; reply still at 1 Mbps
    assert ph.ping(port, 2)[1] == COMM_RX_TIMEOUT
    assert ph.ping(port, 1)[1] == COMM_SUCCESS
    port.setBaudRate(2_000_000)
    assert ph.ping(port, 2)[:2] == (ct.MODEL_NUMBER, COMM_SUCCESS)
    assert ph.ping(port, 1)[1] == COMM_RX_TIMEOUT


def test_secondary_id_is_obeyed_silently(sdk):
    port, ph = sdk
    for sid in (1, 3):
        ok(ph.write1ByteTxRx(port, sid, 12, 20))  # Secondary ID 20
    assert ph.write1ByteTxRx(port, 20, ct.ADDR_LED, 1)[0] == COMM_RX_TIMEOUT  # no status for it
    assert [ph.read1ByteTxRx(port, sid, ct.ADDR_LED)[0] for sid in IDS] == [1, 0, 1, 0]


def test_status_return_level(sdk):
    port, ph = sdk
    ok(ph.write1ByteTxRx(port, 1, ct.ADDR_STATUS_RETURN_LEVEL, 1))  # PING and READ only
    assert ph.write1ByteTxRx(port, 1, ct.ADDR_LED, 1)[0] == COMM_RX_TIMEOUT
    assert ph.read1ByteTxRx(port, 1, ct.ADDR_LED) == (1, COMM_SUCCESS, 0)  # the write was applied


# -- raw packets: rules the SDK cannot exercise -------------------------------------------------------

def test_crc_error_reply(raw):
    bad = bytearray(pk.build_instruction(1, pk.READ, bytes([132, 0, 4, 0])))
    bad[-2] ^= 0xFF
    (reply,) = raw.transact(bytes(bad))
    assert (reply.id, reply.error, reply.data) == (1, pk.ERR_CRC, b"")
    bad_bc = bytearray(pk.build_instruction(pk.BROADCAST_ID, pk.PING))
    bad_bc[-1] ^= 0x01
    assert raw.transact(bytes(bad_bc), timeout=0.1) == []


def test_byte_stuffing_both_directions(raw):
    # WRITE Goal PWM = -1 (FF FF) and Goal Current = -3 (FD FF): the parameters hold FF FF FD, so the
    # packet carries FF FF FD FD. Written out by hand (only the CRC is computed).
    body = bytes([0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x0A, 0x00, 0x03, 0x64, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0xFF])
    (reply,) = raw.transact(body + pk.crc16(body).to_bytes(2, "little"))
    assert reply.error == 0
    raw.send(pk.build_instruction(1, pk.READ, bytes([0x64, 0, 4, 0])))
    data = raw.read_raw(timeout=0.5, until=16)
    assert data[:7] == bytes([0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x09, 0x00])  # length counts the stuffing
    assert data[7:14] == bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0xFF])
    assert data[14:16] == pk.crc16(data[:14]).to_bytes(2, "little")


def test_broadcast_read_and_write_get_no_reply(raw, emu):
    assert raw.transact(pk.build_instruction(pk.BROADCAST_ID, pk.READ, bytes([132, 0, 4, 0])), 0.1) == []
    assert raw.transact(pk.build_instruction(pk.BROADCAST_ID, pk.WRITE, bytes([65, 0, 1])), 0.1) == []
    assert all(s["present_position"] == 2048 for s in emu.control.state()["servos"].values())
    (reply,) = raw.transact(pk.build_instruction(3, pk.READ, bytes([65, 0, 1, 0])))
    assert reply.data == b"\x01"  # the broadcast WRITE was applied to every servo


def test_data_length_errors(raw):
    (r,) = raw.transact(pk.build_instruction(1, pk.WRITE, bytes([116, 0, 0x10])))  # 1 of 4 bytes
    assert r.error == pk.ERR_DATA_LENGTH
    (r,) = raw.transact(pk.build_instruction(1, pk.WRITE, bytes([118, 0, 0, 0])))  # middle of a field
    assert r.error == pk.ERR_DATA_LENGTH
    (r,) = raw.transact(pk.build_instruction(1, pk.READ, bytes([132, 0, 4])))  # malformed READ
    assert r.error == pk.ERR_DATA_LENGTH


def test_access_errors(raw):
    (r,) = raw.transact(pk.build_instruction(2, pk.WRITE, bytes([64, 0, 1])))  # torque on
    assert r.error == 0
    (r,) = raw.transact(pk.build_instruction(2, pk.WRITE, bytes([9, 0, 0])))  # EEPROM while torque on
    assert r.error == pk.ERR_ACCESS
    (r,) = raw.transact(pk.build_instruction(2, pk.WRITE, bytes([132, 0, 0, 0, 0, 0])))  # read-only
    assert r.error == pk.ERR_ACCESS
    (r,) = raw.transact(pk.build_instruction(2, pk.WRITE, bytes([66, 0, 0])))  # reserved address
    assert r.error == pk.ERR_ACCESS
    (r,) = raw.transact(pk.build_instruction(2, pk.READ, bytes([0x90, 0x02, 8, 0])))  # past the table
    assert r.error == pk.ERR_ACCESS
    (r,) = raw.transact(pk.build_instruction(2, pk.WRITE, bytes([64, 0, 0])))  # torque off
    (r,) = raw.transact(pk.build_instruction(2, pk.WRITE, bytes([9, 0, 0])))  # now EEPROM is open
    assert r.error == 0


def test_data_range_and_limit_errors(raw):
    goal = pk.build_instruction(1, pk.WRITE, bytes([116, 0]) + (5000).to_bytes(4, "little"))
    (r,) = raw.transact(goal)
    assert r.error == pk.ERR_DATA_LIMIT
    (r,) = raw.transact(pk.build_instruction(1, pk.WRITE, bytes([48, 0]) + (3000).to_bytes(4, "little")))
    assert r.error == 0  # Max Position Limit 3000
    (r,) = raw.transact(pk.build_instruction(1, pk.WRITE, bytes([116, 0]) + (3001).to_bytes(4, "little")))
    assert r.error == pk.ERR_DATA_LIMIT
    (r,) = raw.transact(pk.build_instruction(1, pk.WRITE, bytes([116, 0]) + (2999).to_bytes(4, "little")))
    assert r.error == 0
    (r,) = raw.transact(pk.build_instruction(1, pk.WRITE, bytes([11, 0, 2])))  # no operating mode 2
    assert r.error == pk.ERR_DATA_RANGE
    (r,) = raw.transact(pk.build_instruction(1, pk.WRITE, bytes([7, 0, 253])))  # ID 253
    assert r.error == pk.ERR_DATA_RANGE
    (r,) = raw.transact(pk.build_instruction(1, 0x77))  # no such instruction
    assert r.error == pk.ERR_INSTRUCTION


def test_garbage_on_the_bus_is_skipped(raw, emu):
    (r,) = raw.transact(b"\x00\xff\xff\x13\xff\xff\xfd" + pk.build_instruction(2, pk.PING))
    assert (r.id, r.error, r.data[:2]) == (2, 0, (1020).to_bytes(2, "little"))
    raw.send(pk.build_instruction(3, pk.PING)[:6])  # half a packet, then silence
    time.sleep(0.1)
    (r,) = raw.transact(pk.build_instruction(3, pk.PING))
    assert r.id == 3
    assert emu.control.state()["stats"]["garbage_bytes"] > 0


# -- control channel and process ------------------------------------------------------------------

def test_control_channel_rejects_bad_commands(emu):
    with pytest.raises(ControlError, match="'explode'.*does not match any of the expected tags"):
        emu.control.request("explode")
    with pytest.raises(ControlError, match="fault: Input should be 'overload'"):
        emu.control.inject(1, "gremlins")
    with pytest.raises(ControlError, match="no servo with ID 9"):
        emu.control.inject(9, "overload")
    with pytest.raises(ControlError, match="drop_rate: Input should be less than or equal to 1"):
        emu.control.set_faults(drop_rate=2)
    with socket.socket(socket.AF_UNIX) as sock:  # not JSON, not an object: an error line, no crash
        sock.connect(str(emu.control_path))
        f = sock.makefile("rwb")
        f.write(b"{nope\n[1, 2]\n")
        f.flush()
        replies = [json.loads(f.readline()) for _ in range(2)]
    assert [r["ok"] for r in replies] == [False, False]
    assert "JSON object" in replies[1]["error"]
    assert emu.control.ping()


def test_sigterm_removes_link_and_socket(short_dir):
    with spawn_emulator(short_dir / "p", ids=[1], faults=["1:overload"], stuck=[1]) as emu:
        assert emu.link.is_symlink()
        s = emu.control.servo(1)
        assert s["hardware_error"] == ct.HW_OVERLOAD and s["stuck"]
    assert emu.process.returncode == 0
    assert not emu.link.exists() and not emu.link.is_symlink()
    assert not emu.control_path.exists()


def test_lightdome_cli_runs_until_sigint(short_dir):
    link = short_dir / "cli"
    proc = subprocess.Popen([sys.executable, "-m", "lightdome", "sim", "servos", "--link", str(link),
                             "--ids", "3,7", "--time-scale", "0"], stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: link.is_symlink() and Path(f"{link}.ctl").exists(), timeout=30, what="the link")
        port = PortHandler(str(link))
        assert port.openPort()
        assert PacketHandler(2.0).ping(port, 7)[:2] == (ct.MODEL_NUMBER, COMM_SUCCESS)
        port.closePort()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not link.is_symlink() and not Path(f"{link}.ctl").exists()
    bad = subprocess.run([sys.executable, "-m", "lightdome.sim.servos", "--link", str(link), "--ids", "1,x"],
                         capture_output=True, text=True, timeout=30,
                         env={**os.environ, "COLUMNS": "200"})  # rich would wrap the message at 80
    assert bad.returncode == 2 and "--ids must be comma-separated integers" in bad.stderr


def test_profile_formula_cases():
    trap = plan_profile(0.0, 0, 1500, velocity=100, acceleration=10, drive_mode=0, velocity_limit=200)
    assert (trap.kind, trap.accel_ms, trap.duration_ms) == (3, 640.0, 640.0 + 960.0)
    assert trap.at(trap.duration_ms / 2000)[0] == pytest.approx(750)
    assert trap.at(0.32)[0] == pytest.approx(0.5 * (100 / 64 / 640) * 320 ** 2)  # accelerating
    tri = plan_profile(0.0, 0, 100, velocity=100, acceleration=10, drive_mode=0, velocity_limit=200)
    assert tri.kind == 2 and tri.duration_ms < 64 * 100 / 10 * 2  # never reaches Profile Velocity
    assert tri.at(tri.duration_ms / 2000)[0] == pytest.approx(50)
    rect = plan_profile(0.0, 0, 1000, velocity=100, acceleration=0, drive_mode=0, velocity_limit=200)
    assert (rect.kind, rect.duration_ms) == (1, 640.0)
    timed = plan_profile(0.0, 4000, 0, velocity=2000, acceleration=500, drive_mode=4, velocity_limit=200)
    assert timed.duration_ms == 2000 and timed.at(1.0)[0] == pytest.approx(2000)
