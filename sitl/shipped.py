"""The configs and scenarios that ship with the package: the repository's ``configs/``, as package data.

``sitl/configs`` is a link to the top-level ``configs/`` (the source, where the product card puts
it), so an editable install reads the repository's files and a wheel carries copies of them under
``sitl/configs/``. Found through ``importlib.resources`` so that the lookup is the installed
package's, not a path relative to a source checkout.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from companion.errors import CompanionError


def configs_dir() -> Path:
    """The shipped ``configs/`` directory of the installed ``sitl`` package."""
    root = files("sitl").joinpath("configs")
    # a zipped install would give a Traversable that is no Path; the SITL reads whole directories
    if not isinstance(root, Path) or not root.is_dir():
        raise CompanionError(f"the shipped configs are missing from the installed sitl package ({root})")
    return root


CONFIG_DIR = configs_dir()
SCENARIO_DIR = CONFIG_DIR / "scenarios"


def scenario_path(name: str) -> Path:
    """The shipped scenario ``name`` (``exp-ramp-25`` → ``configs/scenarios/exp-ramp-25.yaml``)."""
    return SCENARIO_DIR / f"{name}.yaml"


def resolve_scenario(ref: str, base_dir: Path = Path(".")) -> Path:
    """A scenario file (relative to ``base_dir``, then the working folder) or a shipped scenario's
    name; failing both, the path, which the load then names as missing."""
    p = Path(ref)
    for candidate in ((base_dir / p) if not p.is_absolute() else p, p):
        if candidate.is_file():
            return candidate
    shipped = scenario_path(ref)
    if shipped.is_file():
        return shipped
    return base_dir / p
