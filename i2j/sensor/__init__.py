"""The runtime of the image-to-joint sensor: what a loop needs to turn a frame into (value, σ).

:class:`JointSensor` (``joint_sensor``), its checkpoint (``checkpoint``), input preprocessing
(``preprocess``), the networks (``models``) and the apply-only read-out stages — slack inversion
(``slack``), value map (``value_map``), coupled map (``coupled_map``), σ scale, bands and floor —
chained once in ``readout``. Nothing here imports :mod:`i2j.learn` or :mod:`i2j.evaluate`.
"""

from i2j.sensor.joint_sensor import (BLIND_SIGMA, SHIPPED, WEIGHTS_DIR, JointSensor, Measurement,
                                     resolve_model_path)
from i2j.sensor.readout import SIGMA_FLOOR_RAD, ReadOut

__all__ = ["BLIND_SIGMA", "SHIPPED", "SIGMA_FLOOR_RAD", "WEIGHTS_DIR", "JointSensor", "Measurement", "ReadOut",
           "resolve_model_path"]
