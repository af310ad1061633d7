"""The simulated rig's picture: a fixed pinhole camera looking at the arm, drawn with OpenCV.

What it draws, as the paper's photographs show it: a dark surround; a whiteboard behind the arms
with the ceiling lights' reflections; a metal pole at the left and a rail at the top right; both
acrylic bases with their posts; the operative and supportive backbones with their ladders of
spacer disks; the gripper; a green distractor card on the board.

Speed: everything that does not move (board, surround, bases, posts, card) is drawn once per image
size (and per background variant) and cached; a frame is a copy of that plus the arms, drawn
anti-aliased with sub-pixel coordinates (about 90 short lines and three polylines).

Camera: pinhole, looking along −Z, horizontal field of view ``HFOV`` (70°, the Logitech C615's
78° diagonal at 16:9), at (``CAM_X``, ``CAM_Y``, ``CAM_Z``) m in the world frame of
:mod:`rig.sim.arm`; the same view at every image size (focal length ∝ width).

Domain randomisation (``randomize=True``, drawn from ``rng``): background variant (board shift,
reflections, distractor placement), camera-pose jitter (a small rotation, scale and shift of the
picture), lighting gain, gamma and white balance, blur, sensor noise and JPEG quality.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from rig.sim.arm import ArmParams, arm_shape

HFOV = math.radians(70.0)
CAM_X, CAM_Y, CAM_Z = 0.185, 0.19, 0.527   # camera centre, m (looks along −Z at the arm plane Z = 0)
BOARD_Z = -0.20                              # whiteboard plane, m
SHIFT = 4                                    # sub-pixel bits for OpenCV drawing
N_VARIANTS = 8                               # background variants under domain randomisation

# Colours, BGR.
SURROUND = (92, 62, 60)
BOARD = (232, 236, 231)
ARM = (28, 28, 32)
BACKBONE = (70, 70, 72)
SHADOW = (196, 201, 197)


@dataclass(frozen=True)
class View:
    """Pinhole intrinsics for one image size (px) and the camera centre (m)."""

    width: int
    height: int
    f: float
    cx: float
    cy: float
    fy: float = 0.0  # vertical focal length, px (0: the same as f)

    @classmethod
    def of(cls, width: int, height: int, look: "Look | None" = None) -> "View":
        f, cx, cy = (width / 2) / math.tan(HFOV / 2), width / 2, height / 2
        if look is None or look.warp is None:
            return cls(width, height, f, cx, cy)
        sx, sy, dx, dy = look.warp
        s = width / 480.0
        return cls(width, height, sx * f, sx * cx + dx * s, sy * cy + dy * s, sy * f)

    def project(self, pts: np.ndarray, z: float | np.ndarray = 0.0) -> np.ndarray:
        """World points ``[N, 2]`` (X, Y in m) at depth ``z`` (m) → pixel coordinates ``[N, 2]`` float."""
        pts = np.asarray(pts, dtype=np.float64)
        depth = CAM_Z - np.asarray(z, dtype=np.float64)
        x = self.cx + self.f * (pts[:, 0] - CAM_X) / depth
        y = self.cy - (self.fy or self.f) * (pts[:, 1] - CAM_Y) / depth
        return np.stack([x, y], axis=1)


def _fx(p: np.ndarray) -> np.ndarray:
    """Float pixels → OpenCV fixed-point ints (``SHIFT`` fractional bits)."""
    return np.round(p * (1 << SHIFT)).astype(np.int32)


# ------------------------------------------------------------------------------------------------
# The static background.


def _blob(img: np.ndarray, cx: float, cy: float, rx: float, ry: float, gain: float, angle: float = 0.0) -> None:
    """Add a soft bright ellipse (a ceiling light's reflection), in place, float image."""
    h, w = img.shape[:2]
    x0, x1 = int(max(0, cx - 3 * rx)), int(min(w, cx + 3 * rx))
    y0, y1 = int(max(0, cy - 3 * ry)), int(min(h, cy + 3 * ry))
    if x1 <= x0 or y1 <= y0:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    c, s = math.cos(angle), math.sin(angle)
    u = ((xx - cx) * c + (yy - cy) * s) / rx
    v = (-(xx - cx) * s + (yy - cy) * c) / ry
    m = np.exp(-0.5 * (u * u + v * v) ** 2)[..., None]
    img[y0:y1, x0:x1] += gain * m


@dataclass(frozen=True)
class Look:
    """How a scene looks: the camera's framing, the board's colour, the card's place and the arm's
    shape (:class:`rig.sim.arm.ArmParams`). :data:`LOOKS` names them; ``default`` is the picture
    the rest of the project (the shipped ``sim`` model, the tests) is made of.

    Attributes:
        name: the look's name (the background cache's key).
        warp: ``(sx, sy, dx, dy)``: the picture scaled by sx, sy about the origin and shifted by
            dx, dy px (at 480 px wide), as other intrinsics of the same camera (None: as is).
        board: the whiteboard's colour, BGR.
        card: where the distractor card sits in the unrandomised scene: ``right`` (low, right of
            the supportive arm) or ``left`` (high on the board's left, as in the photographs).
        params: the arm's geometry.
    """

    name: str = "default"
    warp: tuple[float, float, float, float] | None = None
    board: tuple[int, int, int] = BOARD
    card: str = "right"
    params: ArmParams = field(default_factory=ArmParams)


#: The photographs' look (measured on photographs 400–800, where a = 11.065 rad): the camera
#: framing them (the bases at x 96 and 332 px, y 297 px; the straight supportive arm's top at
#: y 33 px, at 480×330), the board's grey-green, the card high on the left; the operative arm's
#: curl near its base (its first 40 % carrying 80 % of the bending, the base tangent vertical,
#: a_straight 6.8 rad: its centre line 2.5 px on average from the photographs' at a = 11.065 rad); the
#: upper segment's bending with b (spool radius 4.5 mm, straight at b = −0.25 rad, no slack on the
#: right, the disks closing at b = −5.05 rad: the top of the arm 14 px on average from the photographs'
#: median per band of b, against 38 px with the default arm in this framing).
CCR_LOOK = Look(name="ccr", warp=(1.0737, 1.0147, -32.5, 4.1), board=(192, 207, 204), card="left",
                params=ArmParams(psi_o=0.0, curl_len=0.4, curl_share=0.8, a_straight=6.8, r_b=0.0045, b_zero=-0.25,
                                 b_slack=0.0, b_limit=-4.8))
LOOKS = {"default": Look(), "ccr": CCR_LOOK}


def look_of(look: "Look | str | None") -> Look:
    """A :class:`Look`, or the one :data:`LOOKS` names (None: ``default``)."""
    if look is None or isinstance(look, Look):
        return look or LOOKS["default"]
    if look not in LOOKS:
        raise ValueError(f"unknown look {look!r}: choose one of {', '.join(LOOKS)}")
    return LOOKS[look]


def _background(view: View, variant: int | None, look: Look | None = None) -> np.ndarray:
    """The static scene for one view; ``variant`` None is the default scene, else a randomised one."""
    look = look or LOOKS["default"]
    w, h = view.width, view.height
    s = w / 480.0
    rng = np.random.default_rng(1000 + (variant if variant is not None else -1) + 1)
    jitter = (lambda lo, hi: rng.uniform(lo, hi)) if variant is not None else (lambda lo, hi: 0.5 * (lo + hi))
    img = np.empty((h, w, 3), np.float32)
    img[:] = SURROUND
    # Slow vertical shading of the surround (a curtain lit from above).
    ramp = np.linspace(1.08, 0.85, h, dtype=np.float32)[:, None, None]
    img *= ramp
    # Whiteboard.
    bx0, bx1 = -0.20 + jitter(-0.04, 0.04), 0.63 + jitter(-0.03, 0.03)
    by0, by1 = -0.05, 0.53 + jitter(-0.03, 0.03)
    corners = view.project(np.array([[bx0, by1], [bx1, by1], [bx1, by0], [bx0, by0]]), BOARD_Z)
    (x0, y0), (x1, y1) = corners[0], corners[2]
    board = np.zeros((h, w), np.uint8)
    r = int(10 * s)
    cv2.rectangle(board, (int(x0) + r, int(y0)), (int(x1) - r, int(y1)), 255, -1)
    cv2.rectangle(board, (int(x0), int(y0) + r), (int(x1), int(y1) - r), 255, -1)
    for cx_, cy_ in ((x0 + r, y0 + r), (x1 - r, y0 + r), (x0 + r, y1 - r), (x1 - r, y1 - r)):
        cv2.circle(board, (int(cx_), int(cy_)), r, 255, -1)
    board = cv2.GaussianBlur(board, (0, 0), 0.8 * s).astype(np.float32)[..., None] / 255.0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u = (xx - 0.5 * (x0 + x1)) / max(1.0, x1 - x0)
    v = (yy - 0.5 * (y0 + y1)) / max(1.0, y1 - y0)
    shade = (1.0 - 0.10 * (u * u + v * v) * 4 - 0.03 * v)[..., None]
    bimg = np.empty_like(img)
    bimg[:] = look.board
    bimg *= shade
    # Ceiling lights reflected on the board (four soft patches, as in the photographs).
    for lx, ly, rx, ry, g in ((0.12, 0.93, 28, 12, 40), (0.34, 0.73, 26, 11, 38),
                              (0.73, 0.78, 22, 15, 38), (0.86, 0.97, 20, 9, 36)):
        lx += jitter(-0.06, 0.06)
        ly += jitter(-0.05, 0.05)
        px = x0 + lx * (x1 - x0)
        py = y1 - ly * (y1 - y0)
        _blob(bimg, px, py, rx * s, ry * s, g * (1.0 + jitter(-0.3, 0.3)), angle=-0.25)
    img = img * (1 - board) + bimg * board
    # Board edge shadow on the right and bottom (it stands off the wall).
    cv2.line(img, (int(x1) + int(2 * s), int(y0) + r), (int(x1) + int(2 * s), int(y1)), tuple(0.6 * c for c in SURROUND),
             max(1, int(3 * s)), cv2.LINE_AA)
    # Metal pole at the left and a rail at the top right (behind the board).
    pole = view.project(np.array([[-0.24, 1.0], [-0.24, -0.3]]), -0.1)
    cv2.line(img, tuple(int(v) for v in pole[0]), tuple(int(v) for v in pole[1]), (150, 150, 158), max(2, int(7 * s)))
    cv2.line(img, (int(pole[0][0] + 4 * s), 0), (int(pole[1][0] + 4 * s), h), (205, 205, 212), max(1, int(2 * s)))
    rail = view.project(np.array([[0.54, 1.0], [0.54, 0.50]]), -0.25)
    cv2.line(img, tuple(int(v) for v in rail[0]), tuple(int(v) for v in rail[1]), (175, 175, 182), max(2, int(6 * s)))
    # Distractor card on the board (green, with a light label and a darker pattern).
    if variant is None and look.card == "left":
        cx_, cy_ = -0.15, 0.45
    elif variant is None:
        cx_, cy_ = 0.575, 0.05
    elif rng.random() < 0.5:
        cx_, cy_ = rng.uniform(-0.18, 0.0), rng.uniform(0.36, 0.47)
    else:
        cx_, cy_ = rng.uniform(0.50, 0.58), rng.uniform(0.0, 0.2)
    card = view.project(np.array([[cx_ - 0.035, cy_ + 0.045], [cx_ + 0.035, cy_ - 0.045]]), BOARD_Z + 0.002)
    (c0x, c0y), (c1x, c1y) = card
    cv2.rectangle(img, (int(c0x), int(c0y)), (int(c1x), int(c1y)), (70, 120, 35), -1, cv2.LINE_AA)
    cv2.rectangle(img, (int(c0x), int(c0y)), (int(c0x + 0.35 * (c1x - c0x)), int(c1y)), (60, 100, 30), -1)
    cv2.rectangle(img, (int(c0x + 0.45 * (c1x - c0x)), int(c0y + 0.15 * (c1y - c0y))),
                  (int(c0x + 0.9 * (c1x - c0x)), int(c0y + 0.35 * (c1y - c0y))), (170, 200, 160), -1)
    for k in range(4):
        yk = c0y + (0.5 + 0.11 * k) * (c1y - c0y)
        cv2.line(img, (int(c0x + 0.45 * (c1x - c0x)), int(yk)), (int(c0x + 0.9 * (c1x - c0x)), int(yk)),
                 (120, 170, 110), max(1, int(s)))
    # Acrylic bases (transparent plates seen from above) with their posts and the arms' feet.
    p = look.params
    for (bx, _), (w0, w1) in ((p.base_o, (-0.11, 0.13)), (p.base_s, (-0.07, 0.14))):
        z_back, z_front = -0.07, 0.07
        quad = np.concatenate([view.project(np.array([[bx + w0, 0.0], [bx + w1, 0.0]]), z_back),
                               view.project(np.array([[bx + w1, 0.0], [bx + w0, 0.0]]), z_front)])
        plate = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(plate, _fx(quad), 255, cv2.LINE_AA, SHIFT)
        a = plate.astype(np.float32)[..., None] / 255.0 * 0.35
        img = img * (1 - a) + np.float32(205) * a
        cv2.polylines(img, [_fx(quad)], True, (230, 232, 235), max(1, int(s)), cv2.LINE_AA, SHIFT)
        front = view.project(np.array([[bx + w0, 0.0], [bx + w1, 0.0]]), z_front)
        below = front + np.array([0.0, 6 * s])
        cv2.line(img, tuple(int(v) for v in front[0]), tuple(int(v) for v in below[0]), (215, 215, 220), max(1, int(s)))
        cv2.line(img, tuple(int(v) for v in front[1]), tuple(int(v) for v in below[1]), (215, 215, 220), max(1, int(s)))
        # Posts: threaded rods at the plate's corners and middle.
        for px_, pz in ((w0 + 0.012, z_back), (w1 - 0.012, z_back), (w0 + 0.03, z_front), (w1 - 0.03, z_front),
                        (0.5 * (w0 + w1) - 0.05, z_back), (0.5 * (w0 + w1) + 0.06, z_front)):
            seg = view.project(np.array([[bx + px_, 0.0], [bx + px_, 0.09]]), pz)
            cv2.line(img, tuple(int(v) for v in seg[0]), tuple(int(v) for v in seg[1]), (62, 62, 70), max(1, int(2.2 * s)),
                     cv2.LINE_AA)
        # The arm's foot (the clamp of the backbone on the base).
        foot = view.project(np.array([[bx - 0.012, 0.0], [bx + 0.012, 0.012]]), 0.0)
        cv2.rectangle(img, tuple(int(v) for v in foot[0]), tuple(int(v) for v in foot[1]), (40, 40, 45), -1)
        bar = view.project(np.array([[bx - 0.03, 0.0], [bx + 0.03, 0.0]]), 0.02)
        cv2.line(img, tuple(int(v) for v in bar[0]), tuple(int(v) for v in bar[1]), (45, 45, 50), max(1, int(3 * s)),
                 cv2.LINE_AA)
    return np.clip(img, 0, 255).astype(np.uint8)


_CACHE: dict[tuple, np.ndarray] = {}


def background(width: int, height: int, variant: int | None = None, look: Look | str | None = None) -> np.ndarray:
    """The cached static scene, ``[H, W, 3]`` uint8 BGR (do not modify it: copy it)."""
    look = look_of(look)
    key = (int(width), int(height), variant) + (() if look.name == "default" else (look.name,))
    bg = _CACHE.get(key)
    if bg is None:
        bg = _background(View.of(int(width), int(height), look), variant, look)
        bg.setflags(write=False)
        _CACHE[key] = bg
    return bg


# ------------------------------------------------------------------------------------------------
# The arm.


def draw_arm(img: np.ndarray, q: dict[str, float], view: View, params: ArmParams | None = None) -> np.ndarray:
    """Draw the arm at joint values ``q`` (rad) onto ``img`` (uint8 BGR, in place); returns ``img``."""
    p = params or ArmParams()
    sh = arm_shape(q, p)
    s = view.width / 480.0
    lines = [view.project(x) for x in (sh.operative, np.concatenate([sh.support_lower, sh.support_upper]))]
    # Soft shadow on the board, offset down-right (cheap: an opaque, slightly darker band).
    off = np.array([4.0 * s, 3.0 * s])
    cv2.polylines(img, [_fx(ln + off) for ln in lines], False, SHADOW, max(1, int(round(7 * s))), cv2.LINE_AA, SHIFT)
    cv2.polylines(img, [_fx(ln) for ln in lines], False, BACKBONE, max(1, int(round(1.5 * s))), cv2.LINE_AA, SHIFT)
    # Spacer disks, seen edge-on: short bars across the backbone.
    n = np.stack([np.cos(sh.disk_angle), -np.sin(sh.disk_angle)], axis=1) * (p.disk_diameter / 2)
    e0 = _fx(view.project(sh.disks + n))
    e1 = _fx(view.project(sh.disks - n))
    t = max(1, int(round(2.0 * s)))
    for a, b in zip(e0.tolist(), e1.tolist()):
        cv2.line(img, a, b, ARM, t, cv2.LINE_AA, SHIFT)
    # Gripper: a dark block along the supportive backbone, with its jaw and the air hose.
    g, ang = sh.gripper, sh.gripper_angle
    tdir = np.array([math.sin(ang), math.cos(ang)])
    ndir = np.array([math.cos(ang), -math.sin(ang)])
    box = np.array([g + 0.02 * tdir + 0.016 * ndir, g + 0.02 * tdir - 0.016 * ndir,
                    g - 0.02 * tdir - 0.016 * ndir, g - 0.02 * tdir + 0.016 * ndir])
    cv2.fillConvexPoly(img, _fx(view.project(box)), (22, 22, 26), cv2.LINE_AA, SHIFT)
    jaw = view.project(np.array([g - 0.024 * ndir, g + 0.024 * ndir]))
    cv2.line(img, *[tuple(v) for v in _fx(jaw).tolist()], (50, 50, 56), max(1, int(round(2 * s))), cv2.LINE_AA, SHIFT)
    hose = view.project(np.array([g + 0.018 * ndir, g + 0.05 * ndir + 0.03 * tdir]))
    cv2.line(img, *[tuple(v) for v in _fx(hose).tolist()], (120, 120, 125), max(1, int(round(s))), cv2.LINE_AA, SHIFT)
    return img


# ------------------------------------------------------------------------------------------------
# The picture.


def _add_noise(img: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian sensor noise of σ grey levels. OpenCV's generator is fast and thread-local; seeding
    it from ``rng`` keeps the picture a function of the seed."""
    cv2.setRNGSeed(int(rng.integers(1, 2**31 - 1)))
    n = np.empty(img.shape, np.int16)
    cv2.randn(n, (0.0, 0.0, 0.0), (sigma, sigma, sigma))
    return cv2.add(img, n, dtype=cv2.CV_8U)


def _randomise(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    s = w / 480.0
    # Camera-pose jitter: a small rotation, scale and shift of the picture.
    ang = rng.uniform(-1.5, 1.5)
    sc = rng.uniform(0.97, 1.03)
    m = cv2.getRotationMatrix2D((w / 2, h / 2), ang, sc)
    m[:, 2] += rng.uniform(-8, 8, 2) * s
    img = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # Lighting gain, gamma and white balance in one per-channel look-up table.
    x = np.arange(256, dtype=np.float32) / 255.0
    gamma = math.exp(rng.uniform(math.log(0.7), math.log(1.4)))
    gain = rng.uniform(0.75, 1.15)
    wb = rng.uniform(0.9, 1.1, 3)
    lut = np.clip(255.0 * gain * wb[None, :] * (x[:, None] ** gamma), 0, 255).astype(np.uint8)
    img = cv2.LUT(img, lut.reshape(256, 1, 3))
    if rng.random() < 0.5:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.2) * s)
    sigma = rng.uniform(0.0, 6.0)
    if sigma > 0.5:
        img = _add_noise(img, sigma, rng)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 96))])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def render(
    q: dict[str, float],
    width: int = 480,
    height: int = 330,
    *,
    randomize: bool = False,
    rng: np.random.Generator | None = None,
    noise: float = 0.0,
    params: ArmParams | None = None,
    look: Look | str | None = None,
) -> np.ndarray:
    """The camera's picture of the arm at the true joint values ``q`` (rad; keys ``a``, ``b``).

    Args:
        width, height: image size, px (480×330 default; the paper's camera 1080×720).
        randomize: domain randomisation, drawn from ``rng`` (required then).
        noise: sensor noise σ, grey levels, drawn from ``rng`` (0: none).
        params: arm geometry (default: the look's).
        look: the scene's look (:data:`LOOKS`; default ``default``).
    Returns:
        ``[height, width, 3]`` uint8 BGR. Without randomisation and noise it is a pure function of
        ``q`` and the size.
    """
    if (randomize or noise > 0) and rng is None:
        raise ValueError("render(randomize=True or noise > 0) needs rng=np.random.default_rng(seed)")
    look = look_of(look)
    view = View.of(width, height, look)
    variant = int(rng.integers(N_VARIANTS)) if randomize else None
    img = background(width, height, variant, look).copy()
    draw_arm(img, q, view, params or look.params)
    if randomize:
        img = _randomise(img, rng)
    if noise > 0:
        img = _add_noise(img, float(noise), rng)
    return img
