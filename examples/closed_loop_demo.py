"""Close the loop on the simulated rig with the Python API: camera → sensor → filter → law → servo.

    python examples/closed_loop_demo.py            # writes closed_loop.rrd; open it with `rerun closed_loop.rrd`
"""

from controller.servo_loop import build_loop, loop_threads
from i2j.sensor import JointSensor
from rig.assembly import open_rig
from rig.load import load_rig
from rig.telemetry import Recorder

sensor = JointSensor.load("sim")                      # the shipped model of the simulated rig (ONNX Runtime where installed)
loop_threads(1, sensor)                               # one network thread: no stalls on a small CPU
with open_rig(load_rig("sim")) as rig, Recorder("closed_loop.rrd", joints=rig.joints) as rec:
    loop = build_loop(rig, sensor, recorder=rec)      # designs the gains, checks their margins
    for name, d in loop.law.designs().items():
        print(f"joint {name}: Kp {d['kp']:.2f}, Ki {d['ki']:.2f}/s, PM {d['pm_deg']:.0f}°, GM {d['gm_db']:.1f} dB")
    for target in ({"a": 10.6, "b": 2.5}, {"a": 9.9, "b": -3.0}, {"b": 0.8}):
        result = loop.run(target, timeout=5.0)        # simulated time: as fast as the computer allows
        for name, j in result.summary()["joints"].items():
            print(f"  {name}: target {j['target']:+.3f}  final {j['final']:+.3f} rad  "
                  f"settled in {j['settle_s']:.2f} s  overshoot {j['overshoot']:.3f} rad")
        if result.stopped:
            print("  stopped by the watchdog:", result.stop_text)
            break
    print("loop compute p99: %.1f ms" % loop.timing()["compute"]["p99_ms"])
print("recording: closed_loop.rrd (open it with: rerun closed_loop.rrd)")
