"""Kinematics of the simulated supportive cooperative continuum robot: joints → backbone shapes.

The scene, as in the paper's photographs: two tendon-driven arms stand on acrylic bases, the
*operative* arm on the left, the *supportive* arm on the right. The operative arm rises from its
base and its tip is held by the pneumatic gripper on the supportive arm's backbone. Joint ``a``
(rad, spool angle) bends the operative arm; joint ``b`` (rad, spool angle) bends the supportive
arm's upper segment, the part above the gripper. Both arms lie in the plane Z = 0 of the world
frame (X to the right, Y up, metres; the operative base at the origin).

Model (piecewise constant curvature, all angles in rad, lengths in m)
--------------------------------------------------------------------
A constant-curvature segment of length ``L`` whose tangent turns by the bending angle θ has,
from a start point p0 and start tangent angle α0 (measured from +Y toward +X),

    α(s) = α0 + θ s / L,
    p(s) = p0 + (L/θ) (cos α0 − cos α(s),  sin α(s) − sin α0)        (θ ≠ 0; a line for θ = 0).

Tendons: a spool of radius ``r`` turned by the joint angle q pulls a tendon by Δl = r q; the
segment bends by θ = Δl / d, with d = 18.55 mm the tendon offset of the paper's rig.

* Operative arm: one segment, length ``L_o``, base tangent tilted by ``psi_o`` toward the
  supportive arm, bending θ_a = (r / d) (a − a_straight). The real labels of ``a`` are large
  (9.51–11.07 rad) because its spool is pre-wound: at a = ``a_straight`` the arm would be straight.
* The gripper sits at the operative tip G. The supportive backbone (length ``L_s``, base
  vertical at ``base_s``) is clamped there, so its lower part is passively bent into the one
  circular arc that leaves the base vertically and passes through G: with (dx, h) = G − base_s,
  its bending is φ = 2 atan2(dx, h) and its length s = φ (dx² + h²) / (2 dx)  (s = h for dx = 0).
* Supportive upper segment: starts at G with the lower part's end tangent, length L_s − s,
  bending θ_b = (r / d) u(b) toward +X for u > 0, where u(b) is the tendon take-up with slack:

      u(b) = max(b, b_limit)      for b < 0         (left tendon pulls; stops at b_limit)
      u(b) = 0                    for 0 ≤ b ≤ b_slack (right tendon slack being taken up)
      u(b) = b − b_slack          for b > b_slack   (right tendon pulls)

  Tendon slack, where the shape of the arm does not change with b: **0 ≤ b ≤ b_slack**
  (default 0 … 1.75 rad, the right tendon hangs loose, as in the real photographs where b from 0
  to about +200° barely moves the segment in the last blocks) and **b ≤ b_limit** (default
  −3.6 rad ≈ −206°: the segment's inner spacer disks have closed up and further spool rotation
  only slackens the paid-out tendon; the photographs at b ≈ −296°, −257° and −208° look alike).

Defaults (:class:`ArmParams`) were chosen by measuring the photographs: base separation 0.338 m,
backbones 0.40 m (DESIGN.md), spool radius 8.5 mm (so that the real label ranges span the
bending seen: θ_a 0.86–1.57 rad over a 9.51–11.07 rad, θ_b ≈ −1.65 … +1.60 rad over b ±5.24 rad).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

# The five set-points of joint a in the real photographs, rad (544.92°, 562.50°, 571.38°, 615.24°, 633.99°).
A_SETPOINTS = tuple(math.radians(x) for x in (544.9242, 562.5024, 571.379391, 615.237, 633.9858))


@dataclass(frozen=True)
class ArmParams:
    """Geometry and tendon parameters of the simulated arm (m, rad)."""

    L_o: float = 0.40            # operative backbone length, m
    L_s: float = 0.40            # supportive backbone length, m
    d: float = 0.01855           # tendon offset from the backbone, m
    r: float = 0.0085            # spool radius, m (both joints)
    base_o: tuple[float, float] = (0.0, 0.0)    # operative base, m
    base_s: tuple[float, float] = (0.338, 0.0)   # supportive base, m
    psi_o: float = math.radians(28.0)           # operative base tangent, from +Y toward +X, rad
    a_straight: float = 7.633    # spool angle a at which the operative arm is straight, rad
    b_slack: float = 1.75        # right tendon slack: 0 ≤ b ≤ b_slack does not bend, rad
    b_limit: float = -3.6        # left bending stops here (disks closed up), rad
    disk_pitch: float = 0.010    # spacer-disk spacing along the backbone, m
    disk_diameter: float = 0.024  # drawn width of a spacer disk, m (as the photographs show)
    curl_len: float = 0.0        # operative curl: the first curl_len × L_o of the arm …
    curl_share: float = 0.0      # … carries this share of θ_a (0, 0: uniform curvature, one segment)
    r_b: float = 0.0             # spool radius of joint b, m (0: r)
    b_zero: float = 0.0          # b at which the upper segment is straight (the slack zone starts there), rad

    def as_dict(self) -> dict:
        return asdict(self)


DEFAULT_Q = {"a": A_SETPOINTS[3], "b": 0.0}


def tendon_takeup(b: float, p: ArmParams) -> float:
    """Effective tendon displacement over spool radius u(b), rad (see the module docstring)."""
    if b < 0.0:
        return max(b, p.b_limit)
    if b <= p.b_slack:
        return 0.0
    return b - p.b_slack


def in_slack(q: dict[str, float], p: ArmParams | None = None, margin: float = 0.0) -> bool:
    """True where joint b is inside a slack zone (the image cannot tell b apart), ``margin`` rad wide."""
    p = p or ArmParams()
    b = float(q.get("b", 0.0)) - p.b_zero
    return (-margin <= b <= p.b_slack + margin) or b <= p.b_limit + margin


def slack_zones(p: ArmParams | None = None) -> dict[str, list[tuple[float, float]]]:
    """Intervals of each joint (rad) over which the shape does not change."""
    p = p or ArmParams()
    return {"a": [], "b": [(-math.inf, p.b_limit + p.b_zero), (p.b_zero, p.b_zero + p.b_slack)]}


def bending(q: dict[str, float], p: ArmParams) -> tuple[float, float]:
    """(θ_a, θ_b) bending angles, rad, from the joints (missing joints take :data:`DEFAULT_Q`)."""
    a = float(q.get("a", DEFAULT_Q["a"]))
    b = float(q.get("b", DEFAULT_Q["b"]))
    k = p.r / p.d
    return k * (a - p.a_straight), (p.r_b or p.r) / p.d * tendon_takeup(b - p.b_zero, p)


def cc_arc(p0: np.ndarray, alpha0: float, theta: float, length: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[N, 2]`` (m) and tangent angles ``[N]`` (rad) at arc lengths ``s`` ``[N]`` of a CC segment."""
    s = np.asarray(s, dtype=np.float64)
    alpha = alpha0 + theta * s / length
    if abs(theta) < 1e-9:
        pts = np.stack([p0[0] + s * math.sin(alpha0), p0[1] + s * math.cos(alpha0)], axis=1)
    else:
        rho = length / theta
        pts = np.stack([p0[0] + rho * (math.cos(alpha0) - np.cos(alpha)),
                        p0[1] + rho * (np.sin(alpha) - math.sin(alpha0))], axis=1)
    return pts, alpha


def operative_arc(base: np.ndarray, theta_a: float, p: ArmParams, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[N, 2]`` (m) and tangent angles ``[N]`` (rad) of the operative arm at arc lengths
    ``s`` ``[N]``: one CC segment, or with ``p.curl_len`` > 0 two, the first ``curl_len · L_o``
    bending ``curl_share · θ_a`` (the real arm's curl near its base) and the rest the remainder."""
    if p.curl_len <= 0.0:
        return cc_arc(base, p.psi_o, theta_a, p.L_o, s)
    s = np.asarray(s, dtype=np.float64)
    l1, th1 = p.curl_len * p.L_o, p.curl_share * theta_a
    pts, alpha = cc_arc(base, p.psi_o, th1, l1, np.minimum(s, l1))
    p1, _ = cc_arc(base, p.psi_o, th1, l1, np.array([l1]))
    far = s > l1
    if far.any():
        pts[far], alpha[far] = cc_arc(p1[0], p.psi_o + th1, theta_a - th1, p.L_o - l1, s[far] - l1)
    return pts, alpha


@dataclass
class ArmShape:
    """The arm's shape in the plane Z = 0 (m, rad).

    Attributes: ``operative``, ``support_lower``, ``support_upper``: backbone points ``[N, 2]``;
    ``disks``: disk centres ``[K, 2]`` and ``disk_angle`` their backbone tangent angles ``[K]``;
    ``gripper`` (the operative tip, ``[2]``) and ``gripper_angle`` (supportive tangent there);
    ``theta_a``, ``theta_b``: bending angles; ``tip_s``: supportive tip ``[2]``.
    """

    operative: np.ndarray
    support_lower: np.ndarray
    support_upper: np.ndarray
    disks: np.ndarray
    disk_angle: np.ndarray
    gripper: np.ndarray
    gripper_angle: float
    theta_a: float
    theta_b: float
    tip_s: np.ndarray = field(default_factory=lambda: np.zeros(2))


def arm_shape(q: dict[str, float], p: ArmParams | None = None, samples: int = 24) -> ArmShape:
    """The backbones and spacer disks for joint values ``q`` (rad; keys ``a``, ``b``)."""
    p = p or ArmParams()
    th_a, th_b = bending(q, p)
    bo = np.asarray(p.base_o, dtype=np.float64)
    bs = np.asarray(p.base_s, dtype=np.float64)
    # Operative arm and its disks.
    s_o = np.linspace(0.0, p.L_o, samples)
    op, _ = operative_arc(bo, th_a, p, s_o)
    n_o = max(2, int(p.L_o / p.disk_pitch))
    d_o, a_o = operative_arc(bo, th_a, p, (np.arange(n_o) + 0.5) * p.L_o / n_o)
    g, _ = operative_arc(bo, th_a, p, np.array([p.L_o]))
    g = g[0]
    # Supportive lower part: the circular arc through G that leaves the base vertically.
    dx, h = float(g[0] - bs[0]), float(g[1] - bs[1])
    if h <= 0:
        raise ValueError(f"the operative tip ({g[0]:.3f}, {g[1]:.3f}) m lies below the supportive base; "
                         "joint a is outside the arm's working range")
    phi = 2.0 * math.atan2(dx, h)
    s_low = h if abs(dx) < 1e-9 else phi * (dx * dx + h * h) / (2.0 * dx)
    s_low = min(s_low, p.L_s - 0.02)
    lo, _ = cc_arc(bs, 0.0, phi, s_low, np.linspace(0.0, s_low, max(4, samples // 3)))
    n_l = max(1, int(round(s_low / p.disk_pitch)))
    d_l, a_l = cc_arc(bs, 0.0, phi, s_low, (np.arange(n_l) + 0.5) * s_low / n_l)
    # Supportive upper segment: bends with b above the gripper.
    L_u = p.L_s - s_low
    up, _ = cc_arc(lo[-1], phi, th_b, L_u, np.linspace(0.0, L_u, samples))
    n_u = max(1, int(round(L_u / p.disk_pitch)))
    d_u, a_u = cc_arc(lo[-1], phi, th_b, L_u, (np.arange(n_u) + 0.5) * L_u / n_u)
    return ArmShape(
        operative=op, support_lower=lo, support_upper=up,
        disks=np.concatenate([d_o, d_l, d_u]), disk_angle=np.concatenate([a_o, a_l, a_u]),
        gripper=g, gripper_angle=phi, theta_a=th_a, theta_b=th_b, tip_s=up[-1],
    )
