"""The gripper driver (pyserial) against its Arduino emulator on a pseudo-terminal."""

from __future__ import annotations

import time

import pytest

from rig.gripper import Gripper, GripperError
from rig.rigfile import GripperConfig
from rig.sim.gripper_emulator import GripperEmulator


def test_grip_and_release_acknowledged():
    with GripperEmulator() as emu, Gripper.from_config(GripperConfig(port=emu.port)) as g:
        assert g.on is False
        g.grip()
        assert emu.on and g.on and g.state() is True
        g.release()
        assert not emu.on and g.state() is False
        assert emu.commands[-3:] == ["?", "G0", "?"]


def test_waits_for_a_booting_board():
    with GripperEmulator(boot_delay=0.5) as emu:
        t0 = time.monotonic()
        with Gripper(emu.port, boot_timeout=3.0) as g:
            assert time.monotonic() - t0 >= 0.45
            g.grip()
            assert emu.on


def test_silent_board_is_a_clear_timeout():
    with GripperEmulator() as emu, Gripper(emu.port, timeout=0.2, retries=2) as g:
        emu.silent = True
        t0 = time.monotonic()
        with pytest.raises(GripperError, match=r"'G1' not acknowledged within 0.2 s after 2 tries"):
            g.grip()
        assert time.monotonic() - t0 >= 0.35
        assert emu.commands.count("G1") == 2


def test_refusal_and_missing_port(tmp_path):
    with GripperEmulator() as emu, Gripper(emu.port) as g:
        emu.refuse = "pressure low"
        with pytest.raises(GripperError, match="refused 'G1': ERR pressure low"):
            g.grip()
    with pytest.raises(GripperError, match="does not exist"):
        Gripper(str(tmp_path / "ttyACM7"))
    with GripperEmulator(boot_delay=10) as emu:
        with pytest.raises(GripperError, match="does not answer"):
            Gripper(emu.port, boot_timeout=0.4)
