"""The Dynamixel driver through the real dynamixel-sdk against the emulated bus on a pseudo-terminal."""

from __future__ import annotations

import math
import os
import time

import dynamixel_sdk as sdk
import pytest

from rig.dynamixel import (
    DynamixelBus, DynamixelServo, PortNotFoundError, PortPermissionError, ServoCorruptError, ServoMissingError,
    ServoModelError, ServoRangeError, ServoSilentError, ServoStatusError,
)
from rig.errors import ServoError
from rig.rigfile import JointConfig
from rig.sim.dynamixel_emulator import DynamixelEmulator, EmulatedServo, crc16


@pytest.fixture
def ax_bus():
    with DynamixelEmulator([(1, "ax-12a"), (2, "ax-12a"), (3, "ax-12a")]) as emu:
        yield emu


@pytest.fixture
def x_bus():
    with DynamixelEmulator([(1, "xl430"), (2, "xm430")]) as emu:
        yield emu


def test_crc_matches_the_sdk():
    data = bytes([0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x02, 0x84, 0x00, 0x04, 0x00])
    assert crc16(data) == sdk.Protocol2PacketHandler().updateCRC(0, list(data), len(data)) == 0x151D


@pytest.mark.parametrize("protocol,models", [(1.0, {1: "ax-12a", 2: "ax-12a"}), (2.0, {1: "xl430", 2: "xm430"})])
def test_ping_and_handshake(protocol, models):
    with DynamixelEmulator(list(models.items())) as emu, DynamixelBus(emu.port, protocol=protocol) as bus:
        found = bus.handshake(models)
        expect = {1: 12, 2: 12} if protocol == 1.0 else {1: 1060, 2: 1020}
        assert found == expect
        assert bus.ping(2) == expect[2]


def test_handshake_lists_every_missing_id(ax_bus):
    with DynamixelBus(ax_bus.port, protocol=1.0, retries=1) as bus:
        with pytest.raises(ServoMissingError) as e:
            bus.handshake({1: "ax-12a", 5: "ax-12a", 7: "ax-12a"})
    assert e.value.missing == [5, 7]
    assert "missing id(s) [5, 7]" in str(e.value) and ax_bus.port in str(e.value)
    assert "[TxRxResult] There is no status packet!" in str(e.value)


def test_wrong_model_named(x_bus):
    with DynamixelBus(x_bus.port, protocol=2.0) as bus:
        with pytest.raises(ServoModelError, match=r"id 2 is model number 1020 \(xm430\), the rig file says xl430"):
            bus.handshake({1: "xl430", 2: "xl430"})


def test_ax12a_goal_written_and_position_read(ax_bus):
    cfg = JointConfig(name="b", servo="dynamixel", port=ax_bus.port, id=1, model="ax-12a",
                      rad_per_tick=0.005113, zero_tick=512)
    servo = DynamixelServo.from_config(cfg)
    try:
        assert servo.read() == pytest.approx(0.0)
        servo.command(0.5)
        goal = ax_bus.servo(1).get("goal_position")
        assert goal == round(512 + 0.5 / 0.005113)
        # 0.5 rad at ~6.2 rad/s takes ~0.08 s: wait for it.
        deadline = time.monotonic() + 2.0
        while abs(servo.read() - 0.5) > 0.006 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert servo.read() == pytest.approx(0.5, abs=0.006)
        state = servo.read_state()
        assert state["q"] == pytest.approx(0.5, abs=0.006) and state["q_dot"] == pytest.approx(0.0, abs=0.1)
        with pytest.raises(ServoRangeError, match="outside ax-12a id 1's range 0..1023"):
            servo.command(3.0)  # 3 rad = 1099 ticks: beyond 300°
    finally:
        servo.close()
    assert ax_bus.servo(1).get("torque_enable") == 0


def test_x_series_extended_position_multi_turn(x_bus):
    cfg = JointConfig(name="a", servo="dynamixel", port=x_bus.port, id=1, model="xl430",
                      rad_per_tick=2 * math.pi / 4096, zero_tick=0)
    servo = DynamixelServo.from_config(cfg)
    try:
        assert x_bus.servo(1).get("operating_mode") == 4
        x_bus.servo(1).pos = 0.0
        servo.command(-2 * math.pi - 0.25)  # more than a turn below zero: negative ticks
        assert x_bus.servo(1).get("goal_position") == round((-2 * math.pi - 0.25) / (2 * math.pi / 4096))
        x_bus.servo(1).set("profile_velocity", 0)
        deadline = time.monotonic() + 3.0
        while abs(servo.read() - (-2 * math.pi - 0.25)) > 0.01 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert servo.read() == pytest.approx(-2 * math.pi - 0.25, abs=0.01)
    finally:
        servo.close()


def test_sync_write_of_several_ids(ax_bus):
    cfgs = [JointConfig(name=n, servo="dynamixel", port=ax_bus.port, id=i, model="ax-12a")
            for n, i in (("a", 1), ("b", 2), ("c", 3))]
    servos = DynamixelServo.from_configs(cfgs)
    try:
        assert servos[0].bus is servos[1].bus is servos[2].bus
        for s in servos:
            s.torque(True)
        before = ax_bus.packets
        DynamixelServo.command_many(servos, [0.1, -0.2, 0.3])
        want = [round(512 + q / 0.005113) for q in (0.1, -0.2, 0.3)]
        deadline = time.monotonic() + 2.0  # a sync write has no reply: wait for the emulator to take it
        while [ax_bus.servo(i).get("goal_position") for i in (1, 2, 3)] != want and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [ax_bus.servo(i).get("goal_position") for i in (1, 2, 3)] == want
        assert ax_bus.packets - before == 1  # one sync-write packet for three servos
    finally:
        for s in servos:
            s.close()
    assert all(ax_bus.servo(i).get("torque_enable") == 0 for i in (1, 2, 3))


def test_sync_read_protocol2(x_bus):
    with DynamixelBus(x_bus.port, protocol=2.0) as bus:
        bus.handshake({1: "xl430", 2: "xm430"})
        x_bus.servo(1).pos, x_bus.servo(2).pos = 1000, -5000
        assert bus.read_many("present_position", [1, 2]) == {1: 1000, 2: -5000}


@pytest.mark.parametrize("protocol,model", [(1.0, "ax-12a"), (2.0, "xm430")])
def test_each_fault_kind_its_own_error(protocol, model):
    with DynamixelEmulator([(1, model)]) as emu, DynamixelBus(emu.port, protocol=protocol, retries=2) as bus:
        bus.handshake({1: model})
        emu.inject(1, "no_reply")
        with pytest.raises(ServoSilentError, match=r"servo id 1 on .* \(read present_position\) does not answer"):
            bus.read(1, "present_position")
        emu.clear_faults()
        emu.inject(1, "bad_checksum")
        with pytest.raises(ServoCorruptError, match=r"\[TxRxResult\] Incorrect status packet!"):
            bus.read(1, "present_position")
        emu.clear_faults()
        emu.inject(1, "error_bits", bits=4)  # overheating
        with pytest.raises(ServoStatusError, match="overheat") as e:
            bus.write(1, "led", 1)
        assert "write led=1" in str(e.value)
        emu.clear_faults()
        # One bad reply is retried away: the retry is what the count is for.
        emu.inject(1, "bad_checksum", count=1)
        assert bus.read(1, "model_number") == emu.servo(1).get("model_number")


def test_angle_limit_error_bit_from_the_servo(ax_bus):
    with DynamixelBus(ax_bus.port, protocol=1.0) as bus:
        bus.handshake({1: "ax-12a"})
        bus.write(1, "ccw_angle_limit", 800)
        with pytest.raises(ServoStatusError, match=r"0x02 \(angle limit\): \[RxPacketError\] Angle limit error!"):
            bus.write(1, "goal_position", 900)


def test_no_port_is_its_own_error(tmp_path):
    with pytest.raises(PortNotFoundError, match="does not exist"):
        DynamixelBus(str(tmp_path / "ttyUSB9")).open()


def test_permission_is_its_own_error(tmp_path):
    with DynamixelEmulator([(1, "ax-12a")]) as emu:
        if os.geteuid() != 0:
            p = tmp_path / "locked"
            p.write_bytes(b"")
            p.chmod(0)
            with pytest.raises(PortPermissionError, match="dialout"):
                DynamixelBus(str(p)).open()
            return
        # As root every file opens: open a root-only pseudo-terminal from a child turned into user nobody.
        os.chmod(emu.port, 0o600)
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: no pytest machinery from here on, only os._exit
            code = 1
            try:
                os.setgid(65534)
                os.setuid(65534)
                DynamixelBus(emu.port).open()
            except PortPermissionError as e:
                os.write(w, str(e).encode())
                code = 7
            except BaseException as e:  # noqa: BLE001
                os.write(w, repr(e).encode())
            os._exit(code)
        os.close(w)
        _, status = os.waitpid(pid, 0)
        text = os.read(r, 4096).decode()
        os.close(r)
        assert os.waitstatus_to_exitcode(status) == 7, text
        assert "no permission to open serial port" in text and "dialout" in text


def test_wheel_mode_velocity(ax_bus):
    cfg = JointConfig(name="w", servo="dynamixel", port=ax_bus.port, id=2, model="ax-12a")
    servo = DynamixelServo.from_configs([cfg], modes={"w": "wheel"})[0]
    try:
        s = ax_bus.servo(2)
        assert (s.get("cw_angle_limit"), s.get("ccw_angle_limit")) == (0, 0)
        assert servo.read() is None
        servo.command_velocity(-1.0)
        raw = s.get("moving_speed")
        assert raw & 0x400 and (raw & 0x3FF) == round(1.0 / (0.111 * 2 * math.pi / 60))
        with pytest.raises(ServoRangeError, match="wheel mode"):
            servo.command(0.1)
    finally:
        servo.close()


def test_latency_timer_sets_the_sdk_timeout(ax_bus):
    with DynamixelBus(ax_bus.port, latency_timer_ms=2, retries=1) as fast, \
            DynamixelBus(ax_bus.port, latency_timer_ms=16, retries=1) as slow:
        times = {}
        for name, bus in (("fast", fast), ("slow", slow)):
            tries = []
            for _ in range(3):
                t0 = time.perf_counter()
                with pytest.raises(ServoSilentError):
                    bus.ping(9)
                tries.append(time.perf_counter() - t0)
            times[name] = min(tries)  # the least disturbed by other jobs on the machine
    assert times["slow"] > 0.030  # 2 × 16 ms + 2 ms
    assert times["fast"] < 0.6 * times["slow"]  # 2 × 2 ms + 2 ms


def test_emulated_servo_moves_at_its_speed():
    s = EmulatedServo(1, "ax-12a", position=0)
    s.set("torque_enable", 1)
    s.set("moving_speed", 300)  # 300 × 0.111 rpm = 3.49 rad/s
    t0 = 100.0
    s._t = t0
    s.set("goal_position", 1000)
    s.step(t0 + 0.1)
    expect = 300 * 0.111 * 2 * math.pi / 60 * 0.1 / (2 * math.pi / (1024 * 360 / 300))
    assert s.pos == pytest.approx(expect, rel=1e-6)


def test_errors_are_servo_errors():
    for cls in (PortNotFoundError, PortPermissionError, ServoSilentError, ServoCorruptError, ServoModelError,
                ServoMissingError, ServoStatusError):
        assert issubclass(cls, ServoError)


def test_emulated_servo_can_follow_a_sim_servo():
    from rig.sim import SimClock, SimServo
    from rig.sim.dynamixel_emulator import SimServoPhysics

    joint = JointConfig(name="b", servo="sim", min=-2.0, max=2.0, sim={"offset": 0.1, "tau": 0.02})
    sim = SimServo(joint, SimClock(realtime=True))
    physics = SimServoPhysics(sim, rad_per_tick=0.005113, zero_tick=512)
    with DynamixelEmulator([EmulatedServo(1, "ax-12a", physics=physics)]) as emu:
        cfg = JointConfig(name="b", servo="dynamixel", port=emu.port, id=1, model="ax-12a")
        servo = DynamixelServo.from_config(cfg)
        try:
            servo.command(0.4)
            deadline = time.monotonic() + 3.0
            while abs(servo.read() - 0.4) > 0.006 and time.monotonic() < deadline:
                time.sleep(0.02)
            # The encoder reports the simulated motor; the hidden truth carries the offset of 0.1.
            assert servo.read() == pytest.approx(0.4, abs=0.006)
            assert physics.true_q() == pytest.approx(0.5, abs=0.006)
            with pytest.raises(ServoStatusError, match="angle limit"):
                servo.command(2.5)  # inside the AX-12A's range, outside the simulated joint's limits
        finally:
            servo.close()


def test_simulated_rig_behind_the_emulator():
    from rig.sim import default_rig
    from rig.sim.dynamixel_emulator import emulate_joints

    emu, joints, physics = emulate_joints(default_rig().joints)
    try:
        servos = DynamixelServo.from_configs(joints)
        try:
            a, b = servos
            assert a.read() == pytest.approx(physics["a"].sim.position, abs=0.006)  # a sits near 10.3 rad
            b.command(1.0)
            deadline = time.monotonic() + 3.0
            while abs(b.read() - 1.0) > 0.01 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert b.read() == pytest.approx(1.0, abs=0.01)
            assert physics["b"].true_q() == pytest.approx(0.03 + 0.98 * 1.0, abs=0.03)  # offset + gain, backlash
        finally:
            for s in servos:
                s.close()
    finally:
        emu.close()


def test_protocol2_byte_stuffing_both_ways(x_bus):
    with DynamixelBus(x_bus.port, protocol=2.0) as bus:
        bus.handshake({1: "xl430"})
        value = 0x00FDFFFF  # little-endian FF FF FD 00: the header pattern, stuffed on the wire
        bus.write(1, "profile_velocity", value)
        assert x_bus.servo(1).get("profile_velocity") == value
        assert bus.read(1, "profile_velocity") == value


def test_close_survives_a_silent_servo(ax_bus):
    cfg = JointConfig(name="b", servo="dynamixel", port=ax_bus.port, id=1, model="ax-12a")
    servo = DynamixelServo.from_configs([cfg], retries=1)[0]
    servo.command(0.2)
    ax_bus.inject(1, "no_reply", count=2)  # the first two torque-off tries get no answer, the third does
    servo.close()
    assert ax_bus.servo(1).get("torque_enable") == 0
    assert not servo.bus.is_open
    servo2 = DynamixelServo.from_configs([cfg], retries=1)[0]
    servo2.command(0.1)
    ax_bus.inject(1, "no_reply")  # gone for good: close still releases the port, and does not raise
    servo2.close()
    assert not servo2.bus.is_open


def test_eeprom_write_with_torque_on_is_refused_by_the_servo(x_bus):
    with DynamixelBus(x_bus.port, protocol=2.0) as bus:
        bus.handshake({1: "xl430"})
        bus.write(1, "torque_enable", 1)
        with pytest.raises(ServoStatusError, match=r"write operating_mode=4.*\[RxPacketError\] Writing or Reading is "
                                                   r"not available.*torque off only"):
            bus.write(1, "operating_mode", 4)


def test_a_failing_joint_closes_the_bus_it_opened(ax_bus):
    ok = JointConfig(name="a", servo="dynamixel", port=ax_bus.port, id=1, model="ax-12a")
    bad = JointConfig(name="b", servo="dynamixel", port=ax_bus.port, id=4, model="ax-12a")
    with pytest.raises(ServoMissingError, match=r"missing id\(s\) \[4\]"):
        DynamixelServo.from_configs([ok, bad], retries=1)
    servo = DynamixelServo.from_config(ok)  # the port was released: it opens again
    try:
        assert servo.bus.is_open and servo.bus._refs == 1
    finally:
        servo.close()
    assert not servo.bus.is_open


@pytest.mark.parametrize("protocol,models", [(1.0, {1: "ax-12a", 2: "ax-12a"}), (2.0, {1: "xl430", 2: "xm430"})])
def test_an_emulator_answering_in_the_drivers_thread_needs_no_thread_of_its_own(protocol, models):
    """With ``answer`` (what the hardware-in-the-loop rig wires) the emulator answers in the driver's
    thread before the packet timeout starts: here its own thread is gone, as starved as a thread can
    be, and every transaction still succeeds; lost replies are still lost, and retried."""
    with DynamixelEmulator(list(models.items())) as emu:
        emu._stop.set()
        emu._thread.join()
        with DynamixelBus(emu.port, protocol=protocol, retries=1) as bus:
            with pytest.raises(ServoSilentError):  # without answer: nobody answers
                bus.ping(1)
        with DynamixelBus(emu.port, protocol=protocol, answer=emu.answer) as bus:
            bus.handshake(models)
            emu.servo(2).pos = 700
            assert bus.read(2, "present_position") == 700
            bus.sync_write("goal_position", {1: 600, 2: 650})
            assert emu.servo(1).get("goal_position") == 600 and emu.servo(2).get("goal_position") == 650
            if protocol == 2.0:
                emu.servo(1).pos = 1000
                assert bus.read_many("present_position", [1, 2]) == {1: 1000, 2: 700}
            emu.inject(1, "no_reply", count=2)  # two lost replies: the third try answers
            assert bus.read(1, "model_number") == emu.servo(1).get("model_number")
            emu.inject(1, "no_reply")
            with pytest.raises(ServoSilentError, match="does not answer after 3 tries"):
                bus.read(1, "present_position")
