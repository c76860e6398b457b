"""A Kinect-like (structured light, first generation) sensor model for rendered frames.

Depth, applied to the exact rendered depth z (metres) with incidence angle theta:
- axial noise, Nguyen, Izadi & Lovell, "Modeling Kinect Sensor Noise for Improved 3D
  Reconstruction and Tracking", 3DIMPVT 2012, eq. (3):
  sigma_z(z, theta) = 0.0012 + 0.0019 (z - 0.4)^2 + 0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2
  (about 1.2 mm at 0.5 m, 5 mm at 1.5 m, 2.3 cm at 3.5 m; Khoshelham & Oude Elberink,
  Sensors 12(2) 2012, report the same quadratic growth, ~4 cm at 5 m);
- quantisation in disparity, as the sensor measures disparity d = f b / z in 1/8 pixel steps
  (Khoshelham & Oude Elberink 2012, eq. 9-10; f = 580 px, b = 7.5 cm): the depth step grows
  as z^2 / (8 f b), 2.9 mm at 1 m, 4.6 cm at 4 m;
- no reading beyond the working range (0.45 .. 4.5 m here), at grazing incidence (theta above
  ~75 deg fades to no reading by ~82 deg; Nguyen et al. find no readings past ~80 deg), on a
  fraction of pixels along depth discontinuities (the projector/camera shadow band), and a
  small random dropout.
Colour: a slowly varying exposure gain (auto-exposure drifting, with occasional steps),
signal-dependent Gaussian noise (shot noise + read noise, sigma^2 = a + b I), 8-bit rounding.

Every random draw comes from a generator seeded by (seed, frame index), so the same seed gives
the same bytes whatever order frames are produced in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SensorModel:
    """Parameters of the sensor model; ``SensorModel.ideal()`` switches every effect off."""

    depth_noise: bool = True
    sigma_a: float = 0.0012           # m, Nguyen et al. 2012 eq. (3)
    sigma_b: float = 0.0019           # m^-1
    sigma_z0: float = 0.4             # m
    sigma_theta: float = 0.0001       # m^0.5, angular term
    focal_baseline: float = 580.0 * 0.075  # px * m; disparity d = focal_baseline / z
    disparity_step: float = 1.0 / 8.0  # px
    min_range: float = 0.45           # m
    max_range: float = 4.5            # m
    grazing_start_deg: float = 75.0
    grazing_end_deg: float = 82.0
    edge_dropout: float = 0.5         # probability of losing a pixel on a depth discontinuity
    edge_jump: float = 0.06           # relative depth jump that counts as a discontinuity
    random_dropout: float = 0.003
    exposure: bool = True
    exposure_drift: float = 0.01      # log-gain random walk step per frame
    exposure_range: float = 0.18      # |log gain| is kept below this
    exposure_step_prob: float = 0.004  # chance per frame of a sudden exposure step
    read_noise: float = 1.5           # DN (8-bit), sigma at black
    shot_noise: float = 0.05          # DN: variance grows by this per DN of signal (3.5 DN at 200)

    @staticmethod
    def ideal() -> "SensorModel":
        return SensorModel(depth_noise=False, min_range=0.0, max_range=float("inf"), grazing_start_deg=90.0,
                           grazing_end_deg=90.0, edge_dropout=0.0, random_dropout=0.0, exposure=False,
                           read_noise=0.0, shot_noise=0.0)

    def axial_sigma(self, z: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Nguyen et al. 2012 eq. (3): axial standard deviation (m) at depth z, incidence theta (rad)."""
        theta = np.minimum(theta, math.radians(89.0))
        return (self.sigma_a + self.sigma_b * (z - self.sigma_z0) ** 2
                + self.sigma_theta / np.sqrt(np.maximum(z, 1e-3)) * theta ** 2 / (math.pi / 2 - theta) ** 2)


def frame_rng(seed: int, index: int, stream: int) -> np.random.Generator:
    """Independent generator for one frame and one purpose (stream)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(index), int(stream)])


def apply_depth_model(z: np.ndarray, cos_incidence: np.ndarray, model: SensorModel, seed: int,
                      index: int) -> np.ndarray:
    """Sensor depth (HxW float32 metres, 0 = no reading) from the exact depth z (0 = nothing hit)."""
    rng = frame_rng(seed, index, 1)
    z = z.astype(np.float64)
    valid = z > 0
    theta = np.arccos(np.clip(cos_incidence, 0.0, 1.0))
    out = z.copy()
    if model.depth_noise:
        sigma = model.axial_sigma(np.where(valid, z, 1.0), theta)
        out = z + sigma * rng.standard_normal(z.shape)
        # Quantise in disparity (Khoshelham & Oude Elberink 2012, eq. 9-10).
        d = model.focal_baseline / np.maximum(out, 1e-3)
        d = np.round(d / model.disparity_step) * model.disparity_step
        out = model.focal_baseline / np.maximum(d, 1e-6)
    keep = valid & (z >= model.min_range) & (z <= model.max_range)
    if model.grazing_end_deg < 90.0:
        deg = np.degrees(theta)
        span = max(model.grazing_end_deg - model.grazing_start_deg, 1e-6)
        p_lose = np.clip((deg - model.grazing_start_deg) / span, 0.0, 1.0)
        keep &= rng.random(z.shape) >= p_lose
    if model.edge_dropout > 0:
        edge = np.zeros(z.shape, bool)
        zz = np.where(valid, z, 0.0)
        for a, b in ((zz[:, 1:], zz[:, :-1]), (zz[1:, :], zz[:-1, :])):
            jump = np.abs(a - b) > model.edge_jump * np.maximum(a, b)
            if a.shape[1] != z.shape[1]:
                edge[:, 1:] |= jump
                edge[:, :-1] |= jump
            else:
                edge[1:, :] |= jump
                edge[:-1, :] |= jump
        keep &= ~(edge & (rng.random(z.shape) < model.edge_dropout))
    if model.random_dropout > 0:
        keep &= rng.random(z.shape) >= model.random_dropout
    return np.where(keep, out, 0.0).astype(np.float32)


class Exposure:
    """Auto-exposure gain over a sequence: log-gain random walk with rare steps, bounded.

    The walk is driven by per-frame seeded draws, so gain(k) depends only on (seed, k' <= k);
    frames must be asked for in order (0, 1, 2, ...), which is how sequences are written.
    """

    def __init__(self, model: SensorModel, seed: int):
        self.model = model
        self.seed = seed
        self.log_gain = 0.0
        self.next_index = 0

    def gain(self, index: int) -> float:
        if not self.model.exposure:
            return 1.0
        if index != self.next_index:
            raise ValueError(f"exposure asked for frame {index}, expected {self.next_index} (frames in order)")
        rng = frame_rng(self.seed, index, 2)
        step = self.model.exposure_drift * rng.standard_normal()
        if rng.random() < self.model.exposure_step_prob:
            step += rng.choice([-1.0, 1.0]) * 0.5 * self.model.exposure_range
        r = self.model.exposure_range
        # Reflect at the bounds so the gain stays within exp(+-r).
        lg = self.log_gain + step
        if lg > r:
            lg = 2 * r - lg
        if lg < -r:
            lg = -2 * r - lg
        self.log_gain = float(np.clip(lg, -r, r))
        self.next_index += 1
        return math.exp(self.log_gain)


def apply_color_model(rgb: np.ndarray, gain: float, model: SensorModel, seed: int, index: int) -> np.ndarray:
    """8-bit sensor colour (HxWx3 uint8) from linear-ish radiance ``rgb`` (float, 0..255 scale)."""
    img = rgb.astype(np.float32) * np.float32(gain)
    if model.read_noise > 0 or model.shot_noise > 0:
        rng = frame_rng(seed, index, 3)
        sigma = np.sqrt(model.read_noise ** 2 + model.shot_noise * np.maximum(img, 0.0))
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
