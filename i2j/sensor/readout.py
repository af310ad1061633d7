"""The serving chain: the network's raw (value, σ) per joint → the reading the sensor serves.

One definition, used by :class:`i2j.sensor.JointSensor` on every frame and by training
(:mod:`i2j.learn.train`) where it needs the readings as served. The stages, in order, each
present only where the checkpoint's ``calibration[joint]`` carries it:

1. slack inversion (``slack``, :mod:`i2j.sensor.slack`): the visible coordinate through its value
   map and back to the joint, value and σ (before the joint's σ scale);
2. value map (``value_map``, :mod:`i2j.sensor.value_map`): a monotone correction of the reading;
3. coupled map (``coupled_map``, :mod:`i2j.sensor.coupled_map`): a joint's reading corrected by two
   joints' readings, all from the same readings;
4. σ scale (``sigma_scale``) and σ bands (``sigma_bins``: a factor per band of the served value);
5. σ floor (``sigma_floor``; :data:`SIGMA_FLOOR_RAD` where a checkpoint has none).

Angles in rad; arrays ``[N, J]`` in the checkpoint's joint order.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from i2j.errors import CheckpointError
from i2j.sensor.coupled_map import apply_coupled_map, check_coupled_map
from i2j.sensor.slack import SlackReader, check_slack_calibration
from i2j.sensor.value_map import apply_value_map, check_value_map

#: The least σ any joint reports, rad: about one Dynamixel encoder tick (2π/4096 ≈ 1.5e-3 rad).
#: Checkpoints carry a larger per-joint ``sigma_floor`` (see i2j.learn.train SIGMA_FLOOR_FRACTION).
SIGMA_FLOOR_RAD = 1e-3


class ReadOut:
    """A checkpoint's calibration made ready once (checked, knots as arrays) for every frame."""

    def __init__(self, calibration: dict | None, joints: Sequence[str], where: str = "checkpoint") -> None:
        cal = calibration or {}
        self.joints = list(joints)
        self.sigma_scale = np.array([float((cal.get(j) or {}).get("sigma_scale", 1.0)) for j in self.joints])
        # σ never collapses: a checkpoint's own floor (i2j.learn.train SIGMA_FLOOR_*), else one encoder tick
        self.sigma_floor = np.array([float((cal.get(j) or {}).get("sigma_floor", SIGMA_FLOOR_RAD)) for j in self.joints])
        # per band of the predicted value (i2j.learn.sigma_fit.calibrate bins): large where the joint is unreadable
        self.sigma_bins = [(cal.get(j) or {}).get("sigma_bins") for j in self.joints]
        # [(joint column, inner edges [B-1] rad, factors [B])]
        self.bands = []
        for k, (j, bins) in enumerate(zip(self.joints, self.sigma_bins)):
            if not bins:
                continue
            edges, factor = np.asarray(bins["edges"], float), np.asarray(bins["factor"], float)
            if (edges.ndim != 1 or factor.shape != (len(edges) + 1,) or np.any(np.diff(edges) < 0)
                    or not np.all(np.isfinite(factor) & (factor > 0))):
                raise CheckpointError(f"{where}: joint {j}'s sigma_bins are malformed ({len(edges)} "
                                      f"edges, {factor.size} factors; need sorted edges and one more positive "
                                      "factor): the file is damaged or not from 'i2j train'")
            self.bands.append((k, edges, factor))
        # [(joint column, knots x, knots y)]
        self.maps = [(k, *check_value_map(cal[j]["value_map"], f"{where}: joint {j}'s value_map"))
                     for k, j in enumerate(self.joints) if (cal.get(j) or {}).get("value_map")]
        # [(joint column, other joint column, other knots, knots, correction)]
        self.coupled = [(k, *check_coupled_map(cal[j]["coupled_map"], self.joints, f"{where}: joint {j}'s coupled_map"))
                        for k, j in enumerate(self.joints) if (cal.get(j) or {}).get("coupled_map")]
        # [(joint column, reader)]
        self.slack = [(k, SlackReader(check_slack_calibration(cal[j]["slack"], f"{where}: joint {j}'s slack")))
                      for k, j in enumerate(self.joints) if (cal.get(j) or {}).get("slack")]
        bad = [j for j, s, f in zip(self.joints, self.sigma_scale, self.sigma_floor)
               if not (np.isfinite(s) and s > 0 and np.isfinite(f) and f > 0)]
        if bad:
            raise CheckpointError(f"{where}: joint(s) {bad} have a sigma_scale or sigma_floor that "
                                  "is not a positive number: the file is damaged or not from 'i2j train'")

    def __call__(self, values: np.ndarray, raw_sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network's ``values`` and raw σ ``[N, J]`` (rad, float64) → the served ``(values,
        sigma)`` ``[N, J]``. ``values`` is corrected in place (and returned)."""
        sigma = raw_sigma * self.sigma_scale
        for j, reader in self.slack:
            values[:, j], sq = reader(values[:, j], raw_sigma[:, j])
            sigma[:, j] = sq * self.sigma_scale[j]
        for j, knots_x, knots_y in self.maps:
            values[:, j] = apply_value_map(values[:, j], knots_x, knots_y)
        if self.coupled:  # every joint's correction from the same readings
            served = values.copy()
            for j, o, ko, k, c in self.coupled:
                values[:, j] = apply_coupled_map(served[:, j], served[:, o], ko, k, c)
        for j, edges, factor in self.bands:
            sigma[:, j] *= factor[np.searchsorted(edges, values[:, j])]
        return values, np.maximum(sigma, self.sigma_floor)

    @property
    def blind_zones(self) -> dict[str, list[tuple[float, float]]]:
        """``{joint: [(lo, hi), ...]}`` (rad) of the joints read through slack zones."""
        return {self.joints[k]: list(reader.zones) for k, reader in self.slack}
