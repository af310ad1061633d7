"""Errors of the estimation layer.

``estimation/`` may import nothing of the project, so it carries its own error rather than
``rig.errors.I2JError``; the command line only looks at the ``exit_code`` attribute.
"""

from __future__ import annotations


class EstimationError(ValueError):
    """Bad input to a filter or smoother: NaN readings, σ ≤ 0, time running backwards,
    unknown joint names, impossible model parameters. The message names the joint and the
    time and says what to send instead."""

    exit_code: int = 2
