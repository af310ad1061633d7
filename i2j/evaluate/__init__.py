"""Judging the sensor: the paper's metrics (``metrics``), evaluation and k-fold cross-validation
(``evaluation``), the paper's experiments beside its figures (``paper``), the report (``report``)
and the sensor's latency bench (``bench``). Imports :mod:`i2j.learn` and :mod:`i2j.sensor`.
"""
