"""The simulated rig: a supportive continuum arm that looks and moves like the paper's.

Public API::

    SimClock(realtime=False)                       simulated or real time (rig.sim.clock)
    SimServo(joint_cfg, clock, seed=0, ...)        a position servo with hidden imperfections (rig.sim.servo)
    SimCamera(arm_state, clock, width=480, height=330, fps=30, seed=0, randomize=False,
              latency=0.0, drop=0.0)              renders the arm at 30 fps of the clock (rig.sim.camera)
    SimArm(rig_cfg, clock, seed=0)                 the servos of a simulated rig; .state() → true q
    render(q, width=480, height=330, ...)          one picture of the arm at true joints q (rig.sim.render)
    arm_shape(q), ArmParams, in_slack(q), slack_zones(), A_SETPOINTS   kinematics (rig.sim.arm)
    default_rig()                                  the built-in rig of ``--rig sim`` (rig.sim.default)

The Dynamixel and gripper emulators (``rig.sim.dynamixel_emulator``, ``rig.sim.gripper_emulator``)
live here too; import them by their module.
"""

from rig.sim.arm import A_SETPOINTS, ArmParams, arm_shape, in_slack, slack_zones
from rig.sim.camera import SimCamera
from rig.sim.clock import SimClock
from rig.sim.default import default_rig
from rig.sim.render import render
from rig.sim.servo import SimServo
from rig.sim.sim_arm import SimArm

__all__ = ["A_SETPOINTS", "ArmParams", "SimArm", "SimCamera", "SimClock", "SimServo", "arm_shape", "default_rig",
           "in_slack", "render", "slack_zones"]
