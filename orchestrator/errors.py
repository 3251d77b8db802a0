"""Errors a user can act on. Each names the thing at fault and the rule it broke."""

from __future__ import annotations


class SaypickError(Exception):
    """Base of every error saypick reports to users without a traceback."""


class ConfigError(SaypickError):
    """A configuration file or value breaks a rule."""


class ScenarioError(SaypickError):
    """A scenario file breaks a rule of format 1."""

    def __init__(self, source: str, rule: str, line: int | None = None) -> None:
        where = f"{source}:{line}" if line is not None else source
        super().__init__(f"{where}: {rule}")
        self.source = source
        self.rule = rule
        self.line = line


class PluginError(SaypickError):
    """A plugin is unknown, of the wrong kind, broken, or incomplete."""


class TrainingError(SaypickError):
    """Training data or options break a rule."""
