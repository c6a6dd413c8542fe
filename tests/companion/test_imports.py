"""What flies imports nothing of the simulator: every ``companion`` module, imported in a fresh process.

And where the SITL extra is missing (a vehicle install), the commands that need it say what to
install. The missing library is made unimportable in the child (``sys.modules[name] = None``, which
is how Python itself marks a module that cannot be imported), the rest of the install being real.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

IMPORT_ALL = """
import importlib, json, pkgutil, sys
import companion
names = sorted(m.name for m in pkgutil.walk_packages(companion.__path__, "companion."))
for name in names:
    importlib.import_module(name)
print(json.dumps({"modules": names, "loaded": sorted(sys.modules)}))
"""

FORBIDDEN = ("sitl", "numba", "llvmlite", "matplotlib", "ray")


def test_that_importing_every_companion_module_loads_no_sitl_numba_or_matplotlib() -> None:
    out = subprocess.run(
        [sys.executable, "-c", IMPORT_ALL], capture_output=True, text=True, check=True, timeout=300
    )
    found = json.loads(out.stdout)
    assert "companion.daemon" in found["modules"] and "companion.plot" in found["modules"]
    assert len(found["modules"]) > 40
    loaded = sorted({m for m in found["loaded"] if m.split(".")[0] in FORBIDDEN})
    assert not loaded, f"companion imported {loaded}"


def _without(modules: tuple[str, ...], argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    code = (
        "import sys\n"
        f"for name in {modules!r}:\n"
        "    sys.modules[name] = None\n"
        "from companion.cli import main\n"
        f"sys.exit(main({argv!r}))\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=cwd, check=False
    )


@pytest.mark.parametrize(
    ("argv", "command"),
    [(["demo", "--lockstep"], "companion demo"), (["tune", "gains", "spec.yaml"], "companion tune gains")],
)
def test_that_a_sitl_command_without_the_sitl_extra_names_what_to_install(
    tmp_path: Path, argv: list[str], command: str
) -> None:
    done = _without(("numba",), argv, tmp_path)
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith("companion: error: the SITL is not installed (numba missing)")
    assert "pip install 'flight-companion[sitl]'" in done.stderr
    assert "Traceback" not in done.stderr
    assert not list(tmp_path.iterdir())  # nothing flown, nothing written


def test_that_companion_plot_without_matplotlib_names_what_to_install(tmp_path: Path) -> None:
    done = _without(("matplotlib",), ["plot", str(tmp_path / "missing.mcap")], tmp_path)
    assert done.returncode == 2, done.stderr
    assert "companion plot needs matplotlib" in done.stderr
    assert "pip install 'flight-companion[plot]'" in done.stderr
    assert "Traceback" not in done.stderr
