"""The layout of one joint's state in ``estimation.joint_filter.JointFilter``: a flat list of
floats (so a snapshot is a cheap copy), indexed by these names.

``_Q, _D, _B``: the state x = [q rad, d rad/s, b rad]; ``_P00 … _P22``: the upper triangle of its
3×3 covariance P; ``_TACC``: image time of the last accepted reading (s, NaN before any);
``_RUN0``, ``_RUNN``: start time (s) and length of the current run of rejected readings.
"""

_Q, _D, _B, _P00, _P01, _P02, _P11, _P12, _P22, _TACC, _RUN0, _RUNN = range(12)
