"""SITL speed: real-time factors of lockstep flights, oracle and with rendered cameras (one core)."""

from __future__ import annotations

import copy
from pathlib import Path

import cv2
import numpy as np
import yaml

from sitl.lockstep import fly
from sitl.scenario import scenario_from_dict

SCENARIO = Path(__file__).resolve().parent.parent / "configs" / "scenarios" / "exp-flat-floor.yaml"


def _scenario(duration_s: float, size: tuple[int, int] | None) -> dict:
    d = yaml.safe_load(SCENARIO.read_text())
    d = copy.deepcopy(d)
    d["duration_s"] = duration_s
    if size is not None:
        w, h = size
        d["cameras"] = [
            {"name": "down", "mount": "down", "width_px": w, "height_px": h, "rate_hz": 25.0},
            {"name": "forward", "mount": "forward", "width_px": w, "height_px": h, "rate_hz": 25.0},
        ]
    return d


def realtime_factor(duration_s: float, size: tuple[int, int] | None, runs: int) -> float:
    """Median real-time factor of ``runs`` lockstep flights (cameras rendered and sensors run if sized)."""
    rendered = size is not None
    factors = [
        fly(scenario_from_dict(_scenario(duration_s, size)), render=rendered, sensors=rendered).report[
            "realtime_factor"
        ]
        for _ in range(runs)
    ]
    return float(np.median(factors))


def run() -> dict[str, float]:
    """The SITL's real-time factors: oracle flight, and two cameras at 160×120 and 640×480, 25 Hz."""
    cv2.setNumThreads(1)
    return {
        "sitl_rtf_oracle": realtime_factor(60.0, None, runs=3),
        "sitl_rtf_160": realtime_factor(20.0, (160, 120), runs=2),
        "sitl_rtf_640": realtime_factor(10.0, (640, 480), runs=2),
    }


def main() -> None:
    """Print the factors."""
    for key, value in run().items():
        print(f"{key:20s} {value:8.1f}×")


if __name__ == "__main__":
    main()
