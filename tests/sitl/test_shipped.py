"""The shipped configs and scenarios reach the wheel, and sitl finds them in an installed copy.

Builds the wheel from a copy of the source tree (so the build leaves nothing in the checkout),
installs it into a directory of its own, and looks the configs up from there in a fresh process.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
SHIPPED = sorted(str(p.relative_to(CONFIGS)) for p in CONFIGS.rglob("*.yaml"))

LOOKUP = """
import json, sitl, sitl.shipped as s
from sitl.scenario import load_scenario
print(json.dumps({
    "sitl": sitl.__file__,
    "configs": str(s.CONFIG_DIR),
    "found": sorted(str(p.relative_to(s.CONFIG_DIR)) for p in s.CONFIG_DIR.rglob("*.yaml")),
    "scenario": load_scenario(s.scenario_path("exp-ramp-25")).name,
}))
"""


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("wheel")
    src = work / "src"
    shutil.copytree(
        ROOT,
        src,
        symlinks=True,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "out", "build", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis"
        ),
    )
    dist = work / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(dist), str(src)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    (built,) = dist.glob("flight_companion-*.whl")
    return built


def test_that_the_wheel_carries_every_shipped_config_and_scenario(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    assert SHIPPED and "scenarios/exp-ramp-25.yaml" in SHIPPED
    missing = [name for name in SHIPPED if f"sitl/configs/{name}" not in names]
    assert not missing
    assert "sitl/shipped.py" in names and "companion/cli.py" in names


def test_that_the_wheel_requires_no_simulator_or_plotting_library_without_an_extra(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        (meta,) = (n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        requires = Parser().parsestr(z.read(meta).decode()).get_all("Requires-Dist") or []
        (eps,) = (n for n in z.namelist() if n.endswith(".dist-info/entry_points.txt"))
        entry_points = z.read(eps).decode()
    unconditional = {r.split(";")[0].split(">")[0].split("<")[0].strip() for r in requires if ";" not in r}
    assert {"numpy", "pymavlink", "opencv-python-headless"} <= unconditional
    assert not unconditional & {"numba", "matplotlib", "ray", "pytest"}
    assert any(r.startswith("numba") and 'extra == "sitl"' in r for r in requires)
    assert "[companion.commands]" in entry_points
    assert "demo = sitl.companion_commands:demo_main" in entry_points


def test_that_sitl_finds_the_shipped_configs_in_an_installed_wheel(wheel: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    install = [sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--quiet"]
    subprocess.run(
        [*install, "--target", str(site), str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    # the installed copy comes first on the path, and the checkout is not the working directory
    done = subprocess.run(
        [sys.executable, "-c", LOOKUP],
        check=True,
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"},
        timeout=300,
    )
    found = json.loads(done.stdout)
    assert Path(found["sitl"]).is_relative_to(site)
    assert Path(found["configs"]) == site / "sitl" / "configs"
    assert found["found"] == SHIPPED
    assert found["scenario"] == "exp-ramp-25"
