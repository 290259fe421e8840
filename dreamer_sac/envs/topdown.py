"""Ego-centred, heading-up top-down semantic view that works offline on CPU.

MetaDrive 0.4.3's ``TopDownMultiChannel`` has an orientation bug (see ../shared/docs/metadrive.md):
``ObservationWindow._rotate`` rotates by ``deg(heading) + 90`` while ``WorldSurface.pos2pix`` flips
the y axis, so the road only comes out heading-up at heading 0 and is rotated by twice the heading
elsewhere. The canvas is a map view (world x right, world y up), so a vehicle heading ``theta``
points at screen angle ``theta``; turning it to point up needs a counter-clockwise rotation of
``90 - deg(theta)``. The past-positions channel is redrawn in the ego frame with the same metres
to pixels scale as the other channels (the stock one uses twice that scale).

Channels (uint8, C x H x W): road/route, past ego positions, traffic at t, t-5 and t-10 steps.
"""

from __future__ import annotations

import numpy as np

from dreamer_sac.envs.runtime import quiet_simulator

quiet_simulator()  # before pygame is imported

from metadrive.obs.top_down_obs_multi_channel import TopDownMultiChannel  # noqa: E402
from metadrive.utils import import_pygame  # noqa: E402

pygame, _ = import_pygame()


def _heading_up_rotate(window, heading: float):
    rotation = 90.0 - np.rad2deg(heading)
    scale = window.canvas_uncropped.get_size()[0] / window.canvas_rotate.get_size()[0]
    return pygame.transform.rotozoom(window.canvas_rotate, rotation, scale)


def ego_frame_pixels(points: np.ndarray, ego_position: np.ndarray, heading: float, resolution: int,
                     view_range: float) -> np.ndarray:
    """World points (N, 2) -> integer (row, col) pixels of a heading-up view centred on the ego.

    Forward is up (smaller row), the ego's left is the image's left (smaller column).
    """
    diff = np.asarray(points, dtype=np.float64) - np.asarray(ego_position, dtype=np.float64)
    cos, sin = np.cos(heading), np.sin(heading)
    forward = diff[:, 0] * cos + diff[:, 1] * sin
    left = -diff[:, 0] * sin + diff[:, 1] * cos
    scale = resolution / (2.0 * view_range)
    centre = resolution / 2.0
    rows = np.floor(centre - forward * scale).astype(np.int64)
    cols = np.floor(centre - left * scale).astype(np.int64)
    return np.stack([rows, cols], axis=1)


class HeadingUpTopDown(TopDownMultiChannel):
    """``TopDownMultiChannel`` with the rotation fixed and uint8 output in (C, H, W) order."""

    def __init__(self, vehicle_config, resolution: int, view_range: float):
        super().__init__(vehicle_config, onscreen=False, clip_rgb=True, frame_stack=3, post_stack=5,
                         frame_skip=5, resolution=(resolution, resolution), max_distance=view_range)
        self.view_range = float(view_range)

    def init_obs_window(self):
        super().init_obs_window()
        for window in self.obs_window.sub_observations.values():
            window._rotate = _heading_up_rotate.__get__(window)

    @property
    def observation_space(self):
        import gymnasium as gym

        return gym.spaces.Box(0, 255, (5, self.resolution[0], self.resolution[1]), dtype=np.uint8)

    def observe(self, vehicle):
        # Stock output: (H, W, 5) floats in [0, 1] (its uint8 path overflows when doubling the road).
        img = super().observe(vehicle)
        img = np.ascontiguousarray(np.transpose(img, (2, 0, 1)))
        img = np.rint(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)
        img[1] = self._past_positions(vehicle)
        return img

    def _past_positions(self, vehicle) -> np.ndarray:
        res = self.resolution[0]
        channel = np.zeros((res, res), dtype=np.uint8)
        stack = self.stack_past_pos
        if len(stack) == 0:
            return channel
        points = np.asarray([stack[i] for i in self._get_stack_indices(len(stack))])
        pix = ego_frame_pixels(points, np.asarray(vehicle.position), vehicle.heading_theta, res, self.view_range)
        inside = (pix[:, 0] >= 0) & (pix[:, 0] < res) & (pix[:, 1] >= 0) & (pix[:, 1] < res)
        channel[pix[inside, 0], pix[inside, 1]] = 255
        return channel
