"""Shared test set-up: the hypothesis profiles of the fuzzers (``*_fuzz.py``).

``ci`` (the default for the fuzzers) keeps each fuzz test to the small, derandomized budget it asks
for, so the four fuzz modules together take seconds in ``make test``; ``fuzz`` (``make fuzz``, or
``HYPOTHESIS_PROFILE=fuzz``) gives every fuzz test ``FUZZ_EXAMPLES`` examples (20 000 unless set)
drawn afresh each run. Tests other than the fuzzers keep hypothesis' defaults unless
``HYPOTHESIS_PROFILE`` names a profile for the whole run.
"""

from __future__ import annotations

import os
from typing import Any

import pytest
from hypothesis import HealthCheck, settings

_PROFILE_ENV = "HYPOTHESIS_PROFILE"
REAL_TIME_GROUP = "real_time_flights"
_SUPPRESSED = (HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much)

# a fuzz example taking this long is a hang, not a slow machine (each takes milliseconds)
settings.register_profile(
    "ci", derandomize=True, database=None, deadline=2000, suppress_health_check=_SUPPRESSED, print_blob=True
)
settings.register_profile(
    "fuzz",
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "20000")),
    deadline=5000,
    suppress_health_check=_SUPPRESSED,
    print_blob=True,
)
if os.environ.get(_PROFILE_ENV) in ("ci", "fuzz"):
    settings.load_profile(os.environ[_PROFILE_ENV])


def fuzz_settings(ci_examples: int, **overrides: Any) -> settings:
    """Settings of one fuzz test: ``ci_examples`` examples in ``make test``, the profile's under ``fuzz``."""
    if os.environ.get(_PROFILE_ENV) == "fuzz":
        return settings(settings.get_profile("fuzz"), **overrides)
    return settings(settings.get_profile("ci"), max_examples=ci_examples, **overrides)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Group each test by its module for ``--dist loadgroup`` unless it names its group.

    ``loadgroup`` distributes the tests of a group to one worker as ``loadscope`` does a module, so a
    module's fixtures (a flight, a wheel) are still made once. The tests that fly the daemon in real
    time against ``companion-sitl serve`` (a module, or a test of a module) name the group
    ``real_time_flights``: each flight is several processes that need a core between them, so two
    flights never run side by side unless a fixture finds a core to spare for both. The rest of
    those modules (serve alone, a link in the test's process) run beside them, as ``test_serve`` does.
    """
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    items[:] = longest_groups_first(items)


def _group(item: pytest.Item) -> str:
    marker = item.get_closest_marker("xdist_group")
    assert marker is not None
    return str(marker.args[0])


def longest_groups_first(items: list[pytest.Item]) -> list[pytest.Item]:
    """The tests, the groups that take longest first, each group's tests in their order.

    A worker takes the next group when it is done, so a long group taken last keeps one worker busy
    while the other has nothing left. xdist's own order (``--loadscope-reorder``) is by the number of
    tests, which puts a module of one long test (the warm-up from an empty cache, a soak) at the
    end; the Makefile turns it off for this one. The time of a group is not known before it runs:
    the real-time flights, then the groups with tests marked ``slow`` (by how many), then the rest
    by their number of tests stand for it.
    """
    order: dict[str, int] = {}
    count: dict[str, int] = {}
    slow: dict[str, int] = {}
    for item in items:
        group = _group(item)
        order.setdefault(group, len(order))
        count[group] = count.get(group, 0) + 1
        slow[group] = slow.get(group, 0) + (item.get_closest_marker("slow") is not None)

    def rank(group: str) -> tuple[bool, int, int, int]:
        return (group != REAL_TIME_GROUP, -slow[group], -count[group], order[group])

    return sorted(items, key=lambda item: rank(_group(item)))  # stable: a group's order is kept
