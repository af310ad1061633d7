"""estimation — joint state from noisy, late and missing sensor readings. Imports numpy and filterpy only.

- :class:`JointFilter` (``estimation.joint_filter``): the online filter the controller runs.
- :class:`ServoModel` (``estimation.servo_model``): the commanded motion it predicts with.
- :func:`smooth` / :func:`rts_smooth` (``estimation.smoother``): offline RTS smoothing.
- ``estimation.consistency``: NIS, NEES and their χ² bounds.
- :class:`EstimationError` (``estimation.errors``): bad input, exit code 2.
"""

from estimation.errors import EstimationError
from estimation.joint_filter import JointFilter
from estimation.servo_model import ServoModel
from estimation.smoother import Smoothed, rts_smooth, smooth

__all__ = ["EstimationError", "JointFilter", "ServoModel", "Smoothed", "rts_smooth", "smooth"]
