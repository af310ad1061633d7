"""Learning the sensor: training (``train``: the recipe, its named presets in ``presets``), session
adaptation (``adapt``) and the drift fits (``drift``), the fits of the read-out stages the sensor
applies (``sigma_fit``, ``value_map_fit``, ``slack_fit``, ``coupled_map_fit``), and data loading
(``data``). Imports :mod:`i2j.sensor`; nothing on the runtime path imports this package.
"""
