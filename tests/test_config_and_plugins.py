"""Selecting plugins in YAML: the shipped choices resolve, and mistakes are named clearly."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
import yaml

from orchestrator.app import build_plugins
from orchestrator.config import load_config, parse_config
from orchestrator.errors import ConfigError, PluginError
from orchestrator.hookspecs import ENTRY_POINT_GROUP, hookimpl
from orchestrator.registry import PluginRegistry, Plugins
from orchestrator.types import Transcript, Utterance

SAYPICK = [sys.executable, "-m", "orchestrator.cli"]


def default_raw() -> dict:
    return yaml.safe_load(
        (Path(__file__).resolve().parents[1] / "config" / "default.yaml").read_text()
    )


def test_every_builtin_plugin_registers_through_the_entry_point() -> None:
    registry = PluginRegistry.discover()
    assert registry.broken == {}
    found = {(p.kind, p.name) for p in registry.all()}
    for kind, name in load_config().plugins.items():
        assert (kind, name.name) in found
    assert all(p.origin.startswith("saypick (plugins.") for p in registry.all())


def test_plugins_command_lists_name_kind_version_origin() -> None:
    out = subprocess.run([*SAYPICK, "plugins", "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    rows = {(p["kind"], p["name"]): p for p in json.loads(out.stdout)["plugins"]}
    assert rows[("robot", "pybullet")]["version"] == "0.1.0"
    assert "robot_execute" in rows[("robot", "pybullet")]["hooks"]


def _write(tmp_path: Path, raw: dict) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_unknown_plugin_name_names_the_key_the_name_and_the_choices(tmp_path: Path) -> None:
    raw = default_raw()
    raw["plugins"]["robot"] = "ur5-real"
    path = _write(tmp_path, raw)
    out = subprocess.run(
        [*SAYPICK, "run", "--config", str(path), "--say", "x", "--no-bus"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2
    assert "plugins.robot: unknown robot plugin 'ur5-real' (installed: pybullet)" in out.stderr
    assert "Traceback" not in out.stderr


def test_wrong_kind_is_refused(tmp_path: Path) -> None:
    raw = default_raw()
    raw["plugins"]["detector"] = "ompl"
    with pytest.raises(
        PluginError, match="plugins.detector: 'ompl' is a planner plugin, not a detector"
    ):
        build_plugins(parse_config(raw, "bad.yaml"))


def test_a_plugin_whose_import_fails_is_reported_by_name() -> None:
    eps = [
        EntryPoint("shiny", "saypick_no_such_module.plugin", ENTRY_POINT_GROUP),
        EntryPoint("text", "plugins.asr.text", ENTRY_POINT_GROUP),
    ]
    registry = PluginRegistry.discover(eps)
    assert registry.names("asr") == ["text"]  # one broken package hides nothing else
    with pytest.raises(PluginError) as info:
        registry.get("asr", "shiny", "plugins.asr")
    assert "plugins.asr: plugin 'shiny' could not be loaded" in str(info.value)
    assert "ModuleNotFoundError" in str(info.value)
    assert "(installed asr plugins: text)" in str(info.value)


class HalfRobot:
    """A robot plugin that forgot most of its hooks."""

    name = "half"
    kind = "robot"

    def __init__(self, options: dict) -> None:
        pass

    @hookimpl
    def robot_capture(self):  # type: ignore[no-untyped-def]
        return None


class TypoAsr:
    name = "typo"
    kind = "asr"

    def __init__(self, options: dict) -> None:
        pass

    @hookimpl
    def asr_transcribe(self, utterance: Utterance) -> Transcript:
        return Transcript("x")

    @hookimpl
    def asr_transcibe(self, utterance: Utterance) -> Transcript:  # misspelt on purpose
        return Transcript("x")


class Provider:
    @hookimpl
    def saypick_add_plugins(self, register) -> None:  # type: ignore[no-untyped-def]
        register.add(HalfRobot)
        register.add(TypoAsr)


def test_incomplete_and_misspelt_plugins_are_refused_at_start() -> None:
    registry = PluginRegistry()
    registry.add_provider(Provider(), origin="tests")
    plugins = Plugins()
    with pytest.raises(PluginError, match="must implement robot_load_scenario"):
        plugins.install(registry.get("robot", "half", "plugins.robot"), {}, "plugins.robot")
    with pytest.raises(PluginError, match="asr_transcibe"):
        plugins.install(registry.get("asr", "typo", "plugins.asr"), {}, "plugins.asr")


def test_bad_options_name_the_plugin(tmp_path: Path) -> None:
    raw = default_raw()
    raw["plugins"]["asr"] = {"name": "text", "options": {"language": "en"}}
    with pytest.raises(PluginError, match=r"plugins.asr \('text'\): bad options"):
        build_plugins(parse_config(raw, "bad.yaml"))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.update(robots=1), "unknown key 'robots'"),
        (lambda r: r["plugins"].update(gripper="x"), "unknown plugin kind 'plugins.gripper'"),
        (lambda r: r["plugins"].pop("planner"), "'plugins' has no choice for planner"),
        (
            lambda r: r["dialogue"].update(max_clarifications="two"),
            "'dialogue.max_clarifications' must be an integer",
        ),
        (lambda r: r["task"].update(retries=2), "unknown key 'task.retries'"),
        (
            lambda r: r["dialogue"].update(ask_objectness=80),
            "'dialogue.ask_objectness' is an objectness, from 0 to 1, not 80.0",
        ),
        (
            lambda r: r["dialogue"].update(firm_objectness=-0.5),
            "'dialogue.firm_objectness' must not be negative",
        ),
        (lambda r: r.update(robot_id="my robot"), "'robot_id' must match"),
    ],
)
def test_config_mistakes_are_named(change, message: str) -> None:  # type: ignore[no-untyped-def]
    raw = default_raw()
    change(raw)
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_config(raw, "my.yaml")


def test_invalid_yaml_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("plugins:\n  robot: [pybullet\n")
    with pytest.raises(ConfigError, match=r"broken.yaml:3: not valid YAML"):
        load_config(path)


def test_a_file_without_a_dialogue_section_asks_as_the_default_file_does() -> None:
    """Leaving `dialogue:` out must not change when the default grounder asks: the code's
    defaults are config/default.yaml's."""
    raw = default_raw()
    raw.pop("dialogue")
    assert parse_config(raw, "short.yaml").dialogue == parse_config(
        default_raw(), "default.yaml").dialogue
