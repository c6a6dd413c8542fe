"""The SITL extra: the libraries only the simulator, tuning and plotting need.

A vehicle install (``pip install .``) carries ``sitl``'s code but not these; the commands that fly
the SITL check for them first and name what to install.
"""

from __future__ import annotations

from importlib.util import find_spec

from companion.errors import CompanionError

SITL_EXTRA_MODULES = ("numba", "matplotlib")
INSTALL_HINT = "pip install 'flight-companion[sitl]' (in a checkout: make setup)"


class SitlNotInstalledError(CompanionError):
    """A SITL command ran where the SITL extra is not installed."""


def missing_modules() -> list[str]:
    """The SITL extra's libraries that this environment cannot import."""
    return [name for name in SITL_EXTRA_MODULES if find_spec(name) is None]


def require_sitl_extra() -> None:
    """Raise ``SitlNotInstalledError`` naming the missing libraries and the install command."""
    missing = missing_modules()
    if missing:
        raise SitlNotInstalledError(
            f"the SITL is not installed ({', '.join(missing)} missing): {INSTALL_HINT}"
        )
