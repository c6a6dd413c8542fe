"""One exception root for everything the companion reports to a user or an operator."""

from __future__ import annotations


class CompanionError(Exception):
    """Base of every error the companion raises on purpose; its message is meant for a person."""


class ConfigError(CompanionError):
    """A configuration or scenario file is missing, unreadable or has a bad field."""

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        where = f"{source}: {field}" if field else source
        super().__init__(f"{where}: {problem}")


class EstimationError(CompanionError):
    """An estimator was given inputs it cannot use (too few points, degenerate geometry)."""
