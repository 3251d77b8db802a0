"""The YAML configuration: which plugin of each kind, their options, and the task's knobs.

```yaml
robot_id: sim-1
plugins:
  robot: pybullet                 # a name ...
  planner: {name: ompl, options: {planning_time_s: 1.0}}   # ... or a name with options
dialogue: {max_clarifications: 2, object_margin: 0.05, box_margin: 0.1, ask_objectness: 0.8,
          firm_objectness: 0.5}
task: {pick_retries: 1, pressure_threshold_kpa: -30.0, seal_timeout_s: 1.0}
bus: {enabled: true, mode: peer, listen: [tcp/127.0.0.1:7557], multicast_scouting: false}
```
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from orchestrator.errors import ConfigError
from orchestrator.hookspecs import KINDS

DEFAULT_CONFIG = "default.yaml"
_ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")


@dataclass(frozen=True)
class PluginChoice:
    name: str
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DialogueConfig:
    max_clarifications: int = 2
    # Candidates scoring within it of the best are indistinguishable, so the robot asks.
    # Half the listener's training margin (m = 0.1), as config/default.yaml sets it: the
    # default grounder's value also where a file has no `dialogue` section (the lexical
    # grounder's files set 0.1, its full margin).
    object_margin: float = 0.05
    box_margin: float = 0.1
    # A candidate within the margin makes the robot ask only when the detector scored its
    # box at least this (or at least the best candidate's score, where that is lower):
    # demoted second boxes and half boxes may still be chosen, but are not asked about.
    ask_objectness: float = 0.8
    # A best candidate whose box the detector scored under this gives way to a box scored
    # at least this that overlaps it by half or more and scores within the object margin:
    # a sure box over a half box or second box the grounder puts a hair above it. 0: off.
    firm_objectness: float = 0.5
    answer_timeout_s: float = 60.0  # how long `serve` waits for a reply on the bus


@dataclass(frozen=True)
class TaskConfig:
    pick_retries: int = 1
    # A sealed cup on a rigid surface reaches about -80 kPa; a leak stays near 0.
    pressure_threshold_kpa: float = -30.0
    seal_timeout_s: float = 1.0
    release_wait_s: float = 0.5


@dataclass(frozen=True)
class Config:
    robot_id: str
    plugins: dict[str, PluginChoice]
    dialogue: DialogueConfig
    task: TaskConfig
    bus: dict[str, Any]
    source: str


_TOP_KEYS = {"robot_id", "plugins", "dialogue", "task", "bus"}
# settings that compare with a detector's score in [0, 1]
_FRACTIONS = {"ask_objectness", "firm_objectness"}
_TYPE_WORDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


def _section(cls: type, raw: Any, key: str, source: str) -> Any:
    if raw is None:
        return cls()
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: '{key}' must be a mapping")
    allowed = {f.name: f for f in fields(cls)}
    values: dict[str, Any] = {}
    for name, value in raw.items():
        if name not in allowed:
            raise ConfigError(
                f"{source}: unknown key '{key}.{name}' (allowed: {', '.join(sorted(allowed))})"
            )
        default = allowed[name].default
        if isinstance(default, bool) or type(default) is int:
            ok = type(value) is type(default)
        elif isinstance(default, float):
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            value = float(value)
        else:
            ok = isinstance(value, type(default))
        if not ok:
            raise ConfigError(
                f"{source}: '{key}.{name}' must be {_TYPE_WORDS[type(default)]}, not {value!r}"
            )
        values[name] = value
    section = cls(**values)
    for name, value in values.items():
        if isinstance(value, int | float) and name != "pressure_threshold_kpa" and value < 0:
            raise ConfigError(f"{source}: '{key}.{name}' must not be negative")
    for name in sorted(_FRACTIONS & values.keys()):
        if values[name] > 1.0:
            raise ConfigError(f"{source}: '{key}.{name}' is an objectness, from 0 to 1, "
                              f"not {values[name]!r}")
    return section


def parse_config(raw: Any, source: str) -> Config:
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: the configuration must be a mapping")
    for key in raw:
        if key not in _TOP_KEYS:
            raise ConfigError(
                f"{source}: unknown key '{key}' (allowed: {', '.join(sorted(_TOP_KEYS))})"
            )
    robot_id = raw.get("robot_id", "sim-1")
    if not isinstance(robot_id, str) or not _ROBOT_ID_RE.match(robot_id):
        raise ConfigError(f"{source}: 'robot_id' must match [A-Za-z0-9_-]+, not {robot_id!r}")
    plugins_raw = raw.get("plugins")
    if not isinstance(plugins_raw, dict):
        raise ConfigError(f"{source}: 'plugins' must map each kind ({', '.join(KINDS)}) to a name")
    plugins: dict[str, PluginChoice] = {}
    for kind, choice in plugins_raw.items():
        if kind not in KINDS:
            raise ConfigError(
                f"{source}: unknown plugin kind 'plugins.{kind}' (kinds: {', '.join(KINDS)})"
            )
        if isinstance(choice, str):
            plugins[kind] = PluginChoice(choice)
        elif isinstance(choice, dict) and isinstance(choice.get("name"), str):
            extra = set(choice) - {"name", "options"}
            options = choice.get("options") or {}
            if extra or not isinstance(options, dict):
                raise ConfigError(
                    f"{source}: 'plugins.{kind}' takes only 'name' and an 'options' mapping"
                )
            plugins[kind] = PluginChoice(choice["name"], dict(options))
        else:
            raise ConfigError(
                f"{source}: 'plugins.{kind}' must be a plugin name "
                "or {name: ..., options: {...}}"
            )
    missing = [k for k in KINDS if k not in plugins]
    if missing:
        raise ConfigError(f"{source}: 'plugins' has no choice for {', '.join(missing)}")
    bus = raw.get("bus") or {}
    if not isinstance(bus, dict):
        raise ConfigError(f"{source}: 'bus' must be a mapping")
    return Config(
        robot_id=robot_id,
        plugins=plugins,
        dialogue=_section(DialogueConfig, raw.get("dialogue"), "dialogue", source),
        task=_section(TaskConfig, raw.get("task"), "task", source),
        bus=dict(bus),
        source=source,
    )


def load_config(path: str | Path | None = None) -> Config:
    """Read a configuration file; with no path, the shipped default."""
    if path is None:
        text = resources.files("config").joinpath(DEFAULT_CONFIG).read_text(encoding="utf-8")
        source = f"config/{DEFAULT_CONFIG} (shipped)"
    else:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{source}: cannot read the configuration ({exc.strerror})") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{source}:{mark.line + 1}" if mark is not None else source
        raise ConfigError(f"{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    return parse_config(raw, source)

