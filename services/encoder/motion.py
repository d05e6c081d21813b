"""Motion as a second cue: per-cell codes of the motion the camera itself does not explain.

For each new frame of a stream, dense optical flow (OpenCV DIS, medium preset) from the
previous frame is computed at a small working size; the camera's own motion is removed by
fitting one global similarity transform (rotation, scale, translation; RANSAC over a grid of
flow samples, so moving objects do not bias it), unless the fit moves the view by less than
``still`` pixels (a still camera: its fit is noise); the residual speed is averaged per cell
of the feature grid and coded on ``BINS`` Gaussian bumps evenly spaced in log speed (1/20 to
10 px per frame at the working size).  The cosine of two codes falls smoothly with the ratio
of their speeds (about exp(-d^2 / 4 s^2) for a log-speed distance d and bump spacing s:
1.2x 0.97, 2x 0.6, 4x 0.13), so the motion memory can treat motion like appearance: matched
at any position, read and written by the paper's equations.  The result is a (BINS, gh, gw)
tensor on the same grid as the appearance descriptors.

A moving robot: a pan, a zoom or a forward motion of a planar-ish scene is absorbed by the
global fit; parallax of near objects is not (it shows up as residual motion).  Where the fit
carries a pixel out of the view, or within ``EDGE`` pixels of its edge, the flow has nothing
to match (the strip a pan leaves behind): those pixels are left out of their cell's mean speed,
which otherwise read as an unseen speed in one frame of ten of a panning camera.

Example::

    >>> import numpy as np
    >>> cue = MotionCue(grid=(4, 4), size=64)
    >>> a = np.zeros((64, 64, 3), np.uint8)
    >>> cue(a).shape                        # the first frame has no motion
    torch.Size([12, 4, 4])
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from shared.config import MOTION_CHANNELS as BINS  # speed code channels (the wire's layout)

LOG_SPEEDS = np.linspace(np.log(0.05), np.log(10.0), BINS)  # bump centres, px per frame at the working size
SPACING = float(LOG_SPEEDS[1] - LOG_SPEEDS[0])
# px at the working size (one cell: the working size is 3/4 of the input, a cell 16 input px): where a moving camera
# carries a pixel this near the view's edge, or out, its flow is not counted
EDGE = 12.0
FIT_SHARE = 0.5  # the flow samples the camera's fit must explain for its edge to be left out (not a cut's chaos)
MIN_SHARE = 0.5  # a cell with less of its area counted reads as still: a few pixels at the edge are no evidence
VERSION = 2  # of the codes, which a feature cache keys on beside the encoder


class MotionCue:
    """Per-stream motion codes; call it with each frame of one stream in order."""

    def __init__(self, grid: tuple[int, int], size: int = 240, compensate: bool = True, still: float = 0.5) -> None:
        self.grid, self.size, self.compensate, self.still = (int(grid[0]), int(grid[1])), int(size), compensate, still
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        self._prev: np.ndarray | None = None
        at = (np.arange(20, dtype=np.float32) + 0.5) * self.size / 20  # 20 x 20 flow samples for the camera fit
        gy, gx = np.meshgrid(at, at, indexing="ij")
        self._samples = np.stack([gx.ravel(), gy.ravel()], 1)
        self.last_camera_motion = np.zeros(2, np.float32)  # px/frame at the working size
        self._xy: tuple[np.ndarray, np.ndarray] | None = None  # ``_pixels``

    def reset(self) -> None:
        self._prev = None

    def flow(self, gray: np.ndarray) -> np.ndarray | None:
        """Dense flow (size, size, 2) from the previous frame, or None for the first frame."""
        prev, self._prev = self._prev, gray
        if prev is None:
            return None
        return self._dis.calc(prev, gray, None)

    def residual(self, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Flow (h, w, 2) minus the global similarity transform that best explains it (the camera's motion): its x
        and y parts, each (h, w) contiguous (as the speed is taken from them), and the (h, w) pixels whose flow
        counts: None (all of them), or, for a moving camera's fit that explains the flow, those it keeps in the view
        ``EDGE`` within its edge."""
        fx, fy = flow[..., 0], flow[..., 1]
        if not self.compensate:
            return np.ascontiguousarray(fx), np.ascontiguousarray(fy), None
        p = self._samples
        q = p + flow[p[:, 1].astype(int), p[:, 0].astype(int)]
        m, inliers = cv2.estimateAffinePartial2D(p, q, method=cv2.RANSAC, ransacReprojThreshold=1.0, maxIters=200)
        if m is None:
            med = np.median(flow.reshape(-1, 2), 0)
            self.last_camera_motion = med.astype(np.float32)
            return fx - np.float32(med[0]), fy - np.float32(med[1]), None
        est = p @ m[:, :2].T + m[:, 2] - p  # the camera's flow at the samples
        if float(np.sqrt((est * est).sum(1)).mean()) < self.still:
            self.last_camera_motion = np.zeros(2, np.float32)  # a still camera: its fit is only noise
            return np.ascontiguousarray(fx), np.ascontiguousarray(fy), None
        xs, ys = self._pixels(flow.shape[:2])
        (a, b, c), (d, e, f) = ((float(v) for v in row) for row in m)  # python floats: float32 arithmetic below
        self.last_camera_motion = np.array([c, f], np.float32)
        # the camera's flow at each pixel, (A - I) x + t, taken off each component apart: no (h, w, 2) temporaries
        cx, cy = (a - 1.0) * xs + b * ys + c, d * xs + (e - 1.0) * ys + f
        rx, ry = fx - cx, fy - cy
        # within a cell of the view's edge a moving camera's flow is not motion in the world: DIS finds nothing to match
        # where it carries pixels out, and garbage where new ones come in (both edges spiked on a pan, not only the
        # one it leaves: bench/README.md); a thing there is still seen by its appearance, and moving once inside
        if float(inliers.mean()) < FIT_SHARE:
            return rx, ry, None
        h, w = flow.shape[:2]
        return rx, ry, ~((xs + cx < EDGE) | (xs + cx > w - 1 - EDGE) | (ys + cy < EDGE) | (ys + cy > h - 1 - EDGE))

    def _pixels(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(xs, ys) float32 pixel coordinates of a (h, w) flow, made once per size."""
        if self._xy is None or self._xy[0].shape != tuple(shape):
            ys, xs = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
            self._xy = (xs, ys)
        return self._xy

    def codes(self, speed: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        """(size, size) residual speed -> (BINS, gh, gw): each cell's mean speed on Gaussian bumps in log speed;
        with ``valid`` ((size, size) bool), the mean over its valid pixels (under ``MIN_SHARE`` of them: still)."""
        gh, gw = self.grid
        if valid is None:
            cell = cv2.resize(speed.astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA)  # mean per cell
        else:
            share = cv2.resize(valid.astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA)
            kept = cv2.resize(np.where(valid, speed, 0.0).astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA)
            cell = np.where(share >= MIN_SHARE, kept / np.maximum(share, MIN_SHARE), 0.0).astype(np.float32)
        d = np.log(cell + 0.05)[None] - LOG_SPEEDS[:, None, None].astype(np.float32)
        return np.exp(-0.5 * (d / SPACING) ** 2).astype(np.float32)

    def __call__(self, frame: np.ndarray) -> torch.Tensor:
        """One RGB uint8 frame of the stream -> (BINS, gh, gw) float32 motion codes."""
        small = cv2.resize(frame, (self.size, self.size), interpolation=cv2.INTER_AREA)
        gray = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
        f = self.flow(gray)
        if f is None:
            speed, valid = np.zeros((self.size, self.size), np.float32), None
        else:
            rx, ry, valid = self.residual(f)
            speed = cv2.magnitude(rx, ry)
        return torch.from_numpy(np.ascontiguousarray(self.codes(speed, valid)))

    @staticmethod
    def speed_of(code: torch.Tensor) -> torch.Tensor:
        """The mean speed per cell that a (BINS, gh, gw) code stands for (its best bump, refined)."""
        w = code / code.sum(0, keepdim=True).clamp(min=1e-12)
        logs = torch.as_tensor(LOG_SPEEDS, dtype=code.dtype)[:, None, None]
        return ((w * logs).sum(0)).exp() - 0.05
