"""controller — control design, the closed loop, sensorless calibration and offline replay."""
