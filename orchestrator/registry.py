"""Finding plugins (entry points) and wiring the selected ones into pluggy.

Every package, ours included, exposes an object in the `saypick.plugins` entry-point
group that implements `saypick_add_plugins(register)`. Discovery loads each entry point
on its own, so one broken package is reported by name instead of hiding all the others.
The selected plugin of each kind is registered with a pluggy manager holding only that
kind's hookspecs, so a misspelt hook or another kind's hook is caught at start-up.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points
from typing import Any

import pluggy

from orchestrator.errors import PluginError
from orchestrator.hookspecs import (
    ENTRY_POINT_GROUP,
    KINDS,
    PROJECT,
    REQUIRED_HOOKS,
    RegistrationSpec,
)


@dataclass(frozen=True)
class PluginInfo:
    name: str
    kind: str
    cls: type
    version: str
    origin: str  # distribution (or "local") and module
    hooks: tuple[str, ...]


@dataclass
class Register:
    """Handed to `saypick_add_plugins`; collects the classes a package provides."""

    version: str
    origin: str
    added: list[PluginInfo] = field(default_factory=list)

    def add(self, cls: type) -> None:
        name = getattr(cls, "name", None)
        kind = getattr(cls, "kind", None)
        if not isinstance(name, str) or not name:
            raise PluginError(f"{self.origin}: plugin class {cls.__qualname__} has no 'name'")
        if kind not in KINDS:
            raise PluginError(
                f"{self.origin}: plugin '{name}' has kind {kind!r}; kinds are {', '.join(KINDS)}"
            )
        hooks = tuple(
            n
            for n, _ in inspect.getmembers(cls)
            if n.split("_", 1)[0] in KINDS and _is_hook(cls, n)
        )
        self.added.append(PluginInfo(name, kind, cls, self.version, self.origin, hooks))


def _is_hook(cls: type, attr: str) -> bool:
    return hasattr(getattr(cls, attr, None), f"{PROJECT}_impl")


class PluginRegistry:
    """Every plugin that is installed, by kind and name, plus the entry points that broke."""

    def __init__(self) -> None:
        self._plugins: dict[tuple[str, str], PluginInfo] = {}
        self.broken: dict[str, str] = {}  # entry-point name -> why it failed

    @classmethod
    def discover(cls, eps: Iterable[EntryPoint] | None = None) -> PluginRegistry:
        registry = cls()
        for ep in eps if eps is not None else entry_points(group=ENTRY_POINT_GROUP):
            dist = ep.dist
            version = dist.version if dist is not None else "?"
            origin = f"{dist.name if dist is not None else 'unknown'} ({ep.value})"
            try:
                obj = ep.load()
            except Exception as exc:  # a broken third-party package must not hide the others
                registry.broken[ep.name] = f"{origin} failed to import: {type(exc).__name__}: {exc}"
                continue
            try:
                registry.add_provider(obj, version=version, origin=origin)
            except PluginError as exc:
                registry.broken[ep.name] = str(exc)
        return registry

    def add_provider(self, provider: Any, version: str = "local", origin: str = "local") -> None:
        """Register what one module/object's `saypick_add_plugins` hook adds."""
        pm = pluggy.PluginManager(PROJECT)
        pm.add_hookspecs(RegistrationSpec)
        register = Register(version, origin)
        try:
            pm.register(provider)
            pm.hook.saypick_add_plugins(register=register)
        except PluginError:
            raise
        except Exception as exc:
            raise PluginError(
                f"{origin}: saypick_add_plugins failed: {type(exc).__name__}: {exc}"
            ) from exc
        if not register.added:
            raise PluginError(
                f"{origin}: registered no plugin (is saypick_add_plugins marked @hookimpl?)"
            )
        for info in register.added:
            self._plugins[(info.kind, info.name)] = info

    def all(self) -> list[PluginInfo]:
        return sorted(self._plugins.values(), key=lambda p: (p.kind, p.name))

    def names(self, kind: str) -> list[str]:
        return sorted(name for k, name in self._plugins if k == kind)

    def get(self, kind: str, name: str, yaml_key: str) -> PluginInfo:
        """The plugin `name` of `kind`, or an error naming the YAML key and the choices."""
        info = self._plugins.get((kind, name))
        if info is not None:
            return info
        choices = ", ".join(self.names(kind)) or "none installed"
        others = [k for (k, n) in self._plugins if n == name]
        if others:
            raise PluginError(
                f"{yaml_key}: '{name}' is a {others[0]} plugin, not a {kind} plugin "
                f"(installed {kind} plugins: {choices})"
            )
        if name in self.broken:
            raise PluginError(
                f"{yaml_key}: plugin '{name}' could not be loaded: {self.broken[name]} "
                f"(installed {kind} plugins: {choices})"
            )
        raise PluginError(f"{yaml_key}: unknown {kind} plugin '{name}' (installed: {choices})")


class Plugins:
    """The selected plugin instances, one per kind, called through pluggy hooks.

    `plugins.robot.robot_capture()` calls the selected robot's hook; hooks take keyword
    arguments only, and an optional hook the plugin does not implement answers None.
    """

    def __init__(self) -> None:
        self._managers: dict[str, pluggy.PluginManager] = {}
        self.instances: dict[str, Any] = {}
        self.infos: dict[str, PluginInfo] = {}

    def install(self, info: PluginInfo, options: dict[str, Any], yaml_key: str) -> None:
        try:
            instance = info.cls(dict(options))
        except (ValueError, TypeError) as exc:
            raise PluginError(f"{yaml_key} ('{info.name}'): bad options: {exc}") from exc
        pm = pluggy.PluginManager(PROJECT)
        pm.add_hookspecs(KINDS[info.kind])
        try:
            pm.register(instance, name=info.name)
            pm.check_pending()
        except pluggy.PluginValidationError as exc:
            raise PluginError(
                f"{yaml_key} ('{info.name}'): hooks do not match the {info.kind} spec: {exc}"
            ) from exc
        implemented = {impl.name for impl in pm.get_hookcallers(instance) or []}
        missing = [h for h in REQUIRED_HOOKS[info.kind] if h not in implemented]
        if missing:
            raise PluginError(
                f"{yaml_key} ('{info.name}'): a {info.kind} plugin must implement "
                f"{', '.join(missing)}"
            )
        self._managers[info.kind] = pm
        self.instances[info.kind] = instance
        self.infos[info.kind] = info

    def __getattr__(self, kind: str) -> Any:
        managers = self.__dict__.get("_managers", {})
        if kind in managers:
            return managers[kind].hook
        raise AttributeError(f"no {kind} plugin is installed")

    def close(self) -> None:
        if "robot" in self._managers:
            self._managers["robot"].hook.robot_close()
