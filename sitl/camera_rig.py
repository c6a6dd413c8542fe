"""The vehicle's cameras in the SITL: when each frame is exposed, rendering it, when it arrives.

A ``CameraRig`` holds one renderer per camera of a scenario. ``due(t_s)`` tells which frames are
exposed by simulated time ``t_s`` (each camera at its own rate); ``render`` makes the image from
the true pose at that instant and returns it with the timestamp the camera would report (exposure
plus jitter) and the instant it reaches the companion (exposure plus latency).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from companion.measurements import Frame
from sitl.camera import CameraModel, FrameTiming
from sitl.render import Renderer
from sitl.scenario import DEFAULT_CAMERAS, CameraSpec, Scenario
from sitl.world import World


def camera_model(spec: CameraSpec, seed: int) -> CameraModel:
    """The SITL camera of a scenario's camera spec."""
    return CameraModel.from_hfov(
        spec.width_px,
        spec.height_px,
        math.radians(spec.hfov_deg),
        mount=spec.mount,
        distortion=spec.distortion,
        rate_hz=spec.rate_hz,
        latency_s=spec.latency_s,
        timestamp_jitter_s=spec.timestamp_jitter_s,
        pixel_noise_std_grey=spec.pixel_noise_std_grey,
        seed=seed,
        name=spec.name,
    )


@dataclass(frozen=True)
class RenderedFrame:
    """A frame as the companion receives it, with the SITL's knowledge of its true timing."""

    frame: Frame  # t_stamp_s is the camera's (jittered) stamp
    timing: FrameTiming


class CameraRig:
    """One renderer per camera, each frame exposed on its camera's clock."""

    def __init__(self, world: World, cameras: list[CameraModel], rng: np.random.Generator) -> None:
        self.cameras = cameras
        self.renderers = [Renderer(world, cam, rng=np.random.default_rng(cam.seed)) for cam in cameras]
        self._rng = rng
        self._next_seq = [0] * len(cameras)

    @staticmethod
    def for_scenario(scenario: Scenario, world: World) -> CameraRig:
        """The scenario's cameras (down and forward, 160×120, 70°, 25 Hz when it names none)."""
        return CameraRig.from_specs(world, scenario.camera_specs, scenario.seed)

    @staticmethod
    def from_specs(world: World, specs: list[CameraSpec], seed: int) -> CameraRig:
        """Cameras from their specs (the defaults when there are none), seeded from ``seed``."""
        chosen = specs or list(DEFAULT_CAMERAS)
        models = [camera_model(s, seed * 101 + i) for i, s in enumerate(chosen)]
        return CameraRig(world, models, np.random.default_rng(seed + 7))

    def next_stamp_s(self) -> float:
        """The earliest exposure instant not rendered yet."""
        return min(seq / cam.rate_hz for seq, cam in zip(self._next_seq, self.cameras, strict=True))

    def due(self, t_s: float) -> list[tuple[int, FrameTiming]]:
        """The frames exposed at or before ``t_s`` and not rendered yet: (camera index, timing)."""
        out = []
        for i, cam in enumerate(self.cameras):
            while self._next_seq[i] / cam.rate_hz <= t_s + 1e-9:
                out.append((i, cam.frame_timing(self._next_seq[i], self._rng)))
                self._next_seq[i] += 1
        return out

    def render(
        self, index: int, timing: FrameTiming, p_ned_m: ArrayLike, q_body_to_ned: ArrayLike
    ) -> RenderedFrame:
        """Camera ``index``'s image at the true pose of its exposure."""
        image = self.renderers[index].render(np.asarray(p_ned_m), np.asarray(q_body_to_ned))
        return RenderedFrame(Frame(index, timing.t_stamp_s, image, timing.seq), timing)
