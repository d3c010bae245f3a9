"""Synthetic flash recordings with known timing, for tests and benchmarks.

A :class:`FlashScene` holds the flashes in world time (rectangular pulses, ~0.1 s).  Each
:class:`RenderedCamera` films it with its own frame rate, start time, clock rate, exposure,
sensor noise, a moving object, a slowly varying room light, auto exposure (a feedback loop on the
previous frame's mean, as webcams do) and optionally missing some flashes.  Frame ``i`` integrates
the scene over its exposure ``[T_i, T_i + E]`` in world time, so partially lit frames carry the
sub-frame information the real sensor gives, and the 8-bit output clips where the flash saturates.

Because the world times are known, :func:`true_clock_map` gives the exact ``t_b = rate t_a + offset``
between two cameras.  Frames are rendered on the fly (re-iterable, deterministic by seed), so a
stream minutes long costs no memory.

>>> scene = FlashScene(flash_onsets_s=(2.0, 3.5))
>>> a = RenderedCamera(scene, fps=30.0, start_s=0.0, duration_s=5.0)
>>> b = RenderedCamera(scene, fps=25.0, start_s=1.0, duration_s=4.0)
>>> true_clock_map(a, b)
(1.0, -1.0)
>>> [round(t, 3) for t in b.flash_onsets_stream_s()]
[1.0, 2.5]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from hcap.io.frames import Frame, FrameSource


@dataclass(frozen=True)
class FlashScene:
    """The world: flashes (onset times in world seconds) and the light they throw.

    Attributes:
        flash_onsets_s: world time each flash begins.
        flash_duration_s: each flash is a rectangular pulse this long.
        flash_strength: flash light at the centre of its spot, in units of the room light
            (2.5 saturates the centre of a mid-grey scene and leaves the fall-off unsaturated).
        flash_radius: Gaussian radius of the lit spot, as a fraction of the image width.
        ambient_swing, ambient_period_s: the room light varies as 1 + swing sin(2 pi T / period).
    """

    flash_onsets_s: tuple[float, ...]
    flash_duration_s: float = 0.1
    flash_strength: float = 2.5
    flash_radius: float = 0.3
    ambient_swing: float = 0.3
    ambient_period_s: float = 13.0


def _overlap(a0, a1, b0, b1) -> float:
    return max(0.0, min(a1, b1) - max(a0, b0))


class RenderedCamera(FrameSource):
    """A camera filming a :class:`FlashScene` (iterates BGR uint8 frames).

    Args:
        scene: what is filmed.
        fps: nominal frame rate; stream time of frame i is i / fps (its own clock).
        start_s: world time at which frame 0's exposure starts.
        duration_s: length of the recording in the camera's clock (or give ``n_frames``).
        size: (width, height).
        clock_rate: the camera clock runs this much faster than world time (1 + ppm error).
        exposure_fraction: exposure time over frame period.
        noise_std: sensor noise in 8-bit levels.
        auto_exposure: gain follows the previous frame's mean brightness (with lag).
        motion: a bright disc moves across the view.
        missed: indices of scene flashes this camera does not see (occluded, pointing away).
        seed: texture and noise seed.
        jitter_s: frames start up to this much early or late (uniform); the stream then carries
            per-frame ``timestamps`` (its clock), as a camera with measured frame times does.
        texture: spread of the scene's albedo around its mean 0.45 (0.6: from 0.15 to 0.75; 0: a
            flat grey wall).
    """

    def __init__(self, scene: FlashScene, fps: float, start_s: float = 0.0, duration_s: float | None = None,
                 n_frames: int | None = None, size: tuple[int, int] = (160, 120), clock_rate: float = 1.0,
                 exposure_fraction: float = 1.0, noise_std: float = 2.0, auto_exposure: bool = True,
                 motion: bool = True, missed: tuple[int, ...] = (), seed: int = 0, name: str | None = None,
                 jitter_s: float = 0.0, texture: float = 0.6):
        if n_frames is None:
            if duration_s is None:
                raise ValueError("give duration_s or n_frames")
            n_frames = int(round(duration_s * fps))
        self.scene, self.fps, self.start_s, self.n_frames = scene, float(fps), float(start_s), int(n_frames)
        self.size, self.clock_rate, self.exposure_fraction = tuple(size), float(clock_rate), float(exposure_fraction)
        self.noise_std, self.auto_exposure, self.motion = float(noise_std), auto_exposure, motion
        self.missed, self.seed = tuple(missed), seed
        self.path = Path(name or f"rendered-{fps:g}fps-seed{seed}")
        w, h = self.size
        rng = np.random.default_rng(seed)
        # Frame timing jitter (a USB camera's irregular frame starts): frame i starts jitter_i
        # late, and the camera's timestamps (``self.timestamps``, its clock) record it exactly.
        if not 0.0 <= jitter_s < 0.5 / fps:
            raise ValueError(f"jitter_s must be in [0, half a frame), got {jitter_s}")
        self.jitter_s = float(jitter_s)
        self._jitter = np.random.default_rng((seed, 7)).uniform(-jitter_s, jitter_s, self.n_frames) if jitter_s else None
        self.timestamps = np.arange(self.n_frames) / self.fps + self._jitter if jitter_s else None
        tex = gaussian_filter(rng.standard_normal((h, w)), sigma=max(1.0, w / 40))
        tex = (tex - tex.min()) / (np.ptp(tex) + 1e-12)
        if not 0.0 <= texture <= 0.9:
            raise ValueError(f"texture must be in [0, 0.9], got {texture}")
        self.albedo = (0.45 + texture * (tex - 0.5)).astype(np.float32)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy = w * rng.uniform(0.4, 0.6), h * rng.uniform(0.4, 0.6)
        g = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * (scene.flash_radius * w) ** 2))
        # Cut the Gaussian's tail: pixels beyond the spot get no flash light at all, as a flash
        # aimed at a person leaves the far background dark.
        self.flash_map = (np.clip(g - 0.15, 0, None) / 0.85).astype(np.float32)
        self._xx, self._yy = xx, yy
        self.tint = np.array([0.9, 1.0, 0.95], np.float32)  # BGR response of the sensor

    def __len__(self) -> int:
        return self.n_frames

    @property
    def frame_world_period_s(self) -> float:
        return 1.0 / (self.fps * self.clock_rate)

    def world_time(self, index: int) -> float:
        """World time at which frame ``index``'s exposure starts."""
        jitter = float(self._jitter[index]) / self.clock_rate if self._jitter is not None and index < self.n_frames else 0.0
        return self.start_s + index * self.frame_world_period_s + jitter

    def stream_time(self, world_s):
        """The camera's clock reading at world time ``world_s``."""
        return (np.asarray(world_s, dtype=np.float64) - self.start_s) * self.clock_rate * 1.0

    def visible_flashes(self) -> list[int]:
        """Indices of scene flashes this camera sees while recording."""
        end = self.world_time(self.n_frames)
        return [k for k, t in enumerate(self.scene.flash_onsets_s)
                if k not in self.missed and self.start_s <= t and t + self.scene.flash_duration_s <= end]

    def flash_onsets_stream_s(self) -> list[float]:
        """True onsets of the visible flashes in this camera's clock."""
        return [float(self.stream_time(self.scene.flash_onsets_s[k])) for k in self.visible_flashes()]

    def flash_light(self, index: int) -> float:
        """Fraction of a full exposure's worth of flash that frame ``index`` integrates."""
        t0 = self.world_time(index)
        e = self.exposure_fraction * self.frame_world_period_s
        d = self.scene.flash_duration_s
        return sum(_overlap(t0, t0 + e, t, t + d) for k, t in enumerate(self.scene.flash_onsets_s)
                   if k not in self.missed) / e

    def _radiance(self, index: int) -> np.ndarray:
        s = self.scene
        tm = self.world_time(index) + 0.5 * self.exposure_fraction * self.frame_world_period_s
        albedo = self.albedo
        if self.motion:
            w, h = self.size
            ox = w * (0.5 + 0.35 * np.sin(2 * np.pi * tm / 3.1))
            oy = h * (0.5 + 0.25 * np.cos(2 * np.pi * tm / 4.3))
            disc = (self._xx - ox) ** 2 + (self._yy - oy) ** 2 < (0.15 * h) ** 2
            albedo = np.where(disc, np.float32(0.85), albedo)
        ambient = 1.0 + s.ambient_swing * np.sin(2 * np.pi * tm / s.ambient_period_s)
        return albedo * (np.float32(ambient) + np.float32(s.flash_strength * self.flash_light(index)) * self.flash_map)

    def __iter__(self) -> Iterator[Frame]:
        target = 0.4  # mean output level the exposure loop aims at
        gain = target / float(self.albedo.mean())
        rng = np.random.default_rng((self.seed, 1))  # one generator per pass: frames are made in order
        scale = (self.tint * 255.0).astype(np.float32)
        shape = (self.size[1], self.size[0], 3)
        n = int(np.prod(shape))
        # Sensor noise: a window at a random offset into a long Gaussian buffer (drawing fresh
        # normals for every frame would dominate the rendering time); windows at different
        # offsets put different values on each pixel, so frames are independent in practice.
        bank = rng.standard_normal(8 * n + 4096, dtype=np.float32) * np.float32(self.noise_std)
        for i in range(self.n_frames):
            rad = self._radiance(i)
            lin = np.clip(np.float32(gain) * rad, 0.0, 1.0)
            if self.auto_exposure:
                # Correct 30 % of the error each frame, from the frame just taken: a flash darkens
                # the frames after it and the slow room light is tracked with lag.
                gain *= float((target / max(float(lin.mean()), 1e-3)) ** 0.3)
            start = int(rng.integers(0, bank.size - n))
            img = lin[..., None] * scale + bank[start:start + n].reshape(shape)
            img += np.float32(0.5)
            yield Frame(i, self.time_of(i), np.clip(img, 0, 255).astype(np.uint8))


def true_clock_map(a: RenderedCamera, b: RenderedCamera) -> tuple[float, float]:
    """Exact ``(rate, offset_s)`` with ``t_b = rate * t_a + offset_s`` for two cameras of one scene."""
    if a.scene is not b.scene and a.scene != b.scene:
        raise ValueError("the cameras film different scenes")
    rate = b.clock_rate / a.clock_rate
    return float(rate), float(b.clock_rate * (a.start_s - b.start_s))


def write_image_folder(camera: RenderedCamera, folder: str | os.PathLike) -> Path:
    """Write the camera's frames as ``frame_000000.png`` ... into ``folder`` (for CLI tests)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for fr in camera:
        cv2.imwrite(str(folder / f"frame_{fr.index:06d}.png"), fr.image)
    return folder
