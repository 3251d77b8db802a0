"""The zenoh event bus: what a robot process announces, and how other processes watch it.

A robot process (`saypick run` / `serve`) opens one `EventBus`: it listens on the
configured endpoints and publishes under `saypick/<robot>/`:

    state        every transition of the machine (JSON, see orchestrator/messages.py)
    dialogue     what was heard, what the robot said or asked
    perception   boxes and scores of each grounding
    instruction  inbound: `{"schema": 1, "text": ...}` or `{"schema": 1, "abort": true}`
    machine      a queryable answering with the machine structure and its checksum
    alive        a liveliness token, gone when the process ends or dies

Observers and senders open a `BusClient`, which connects to those endpoints and listens
nowhere (`BusConfig.as_client()`). An observer started before the robot sees every
transition of every run, in order, from #1: transitions carry the publishing session in
their attachment, the robot keeps them and answers history queries on its `state` key,
and the observer fetches what it missed (from before it connected, or any gap) before
delivering. The robot's `close()` asks each observer how far it got and waits until all
have the last transition. docs/bus.md has the details.

Zenoh callbacks never run our code directly: they copy the sample and hand it to a
dispatcher thread, so a slow user callback cannot stall zenoh and nothing calls zenoh from
inside a zenoh callback.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import queue
import re
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, TextIO

import zenoh
import zenoh.ext as zext

from orchestrator import messages
from orchestrator.errors import ConfigError, SaypickError
from orchestrator.messages import InstructionMessage, MessageError

log = logging.getLogger("saypick.bus")

PREFIX = "saypick"
OBSERVERS = f"{PREFIX}/@observers"  # a verbatim chunk: `saypick/**` never matches it
JSON = "application/json"
CONNECT_RETRY_MS = 100  # observers started first reconnect this often until the robot is up
ACK_TIMEOUT_S = 3.0  # how long close() waits for observers to catch up, after the linger
FETCH_TIMEOUT_S = 2.0  # a history query to a robot gives up after this
SIDE_CACHE = 100  # dialogue and perception samples kept for late subscribers

__all__ = [
    "BusClient",
    "BusConfig",
    "BusConfigError",
    "BusError",
    "EventBus",
    "InstructionMessage",
    "ReceivedState",
    "check_robot_id",
    "format_state",
    "key",
    "observe",
    "query_machine",
    "send_instruction",
]


class BusConfigError(ConfigError, ValueError):
    """The `bus` section of a configuration breaks a rule."""


class BusError(SaypickError):
    """The bus cannot do what was asked: a port in use, no robot answering, a closed bus."""


def key(robot: str, channel: str) -> str:
    """`saypick/<robot>/<channel>`; robot may be `*` for every robot."""
    return f"{PREFIX}/{robot}/{channel}"


def check_robot_id(robot: str) -> None:
    """Raises BusConfigError (a ValueError) for an id that cannot be a key chunk."""
    if not isinstance(robot, str) or not messages.ROBOT_ID.match(robot):
        raise BusConfigError(f"robot id {robot!r} is invalid: {messages.ROBOT_ID_RULE}")


# --- configuration ----------------------------------------------------------------------

_ENDPOINT = re.compile(r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^?#\s]+)(?P<extra>[?#]\S*)?$")
_HOST_PORT = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>\d+)$")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_PROTOCOLS = (*_IP_PROTOCOLS, "unixsock-stream")
_RULES = {
    "enabled": "true or false",
    "mode": "peer or client",
    "listen": "a list of endpoints such as tcp/127.0.0.1:7557",
    "connect": "a list of endpoints such as tcp/127.0.0.1:7557",
    "multicast_scouting": "true or false",
    "linger_s": "a number of seconds in [0, 60]",
    "history": "an integer in [1, 1000000]",
}


@dataclass(frozen=True)
class BusConfig:
    """The `bus` section of a configuration (see docs/bus.md)."""

    enabled: bool = True
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7557",)  # loopback only
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False  # multicast fails in containers and CI
    linger_s: float = 0.5  # a short run stays up this long so observers can connect
    history: int = 10000  # transitions kept for observers that join late
    where: str = field(default="bus", compare=False, repr=False)  # names keys in errors

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, where: str = "bus") -> BusConfig:
        """Validate a YAML mapping; raises BusConfigError (a ValueError) naming the key."""
        if d is None:
            d = {}
        if not isinstance(d, Mapping):
            raise BusConfigError(f"{where}: must be a mapping of bus settings, got {d!r}")
        unknown = sorted(set(d) - set(_RULES))
        if unknown:
            raise BusConfigError(
                f"{where}.{unknown[0]}: unknown key (known keys: {', '.join(_RULES)})"
            )

        def bad(name: str, value: Any, rule: str | None = None) -> BusConfigError:
            return BusConfigError(f"{where}.{name}: must be {rule or _RULES[name]}, got {value!r}")

        values: dict[str, Any] = {}
        for name in ("enabled", "multicast_scouting"):
            if name in d:
                if not isinstance(d[name], bool):
                    raise bad(name, d[name])
                values[name] = d[name]
        mode = d.get("mode", "peer")
        if mode not in ("peer", "client"):
            raise bad("mode", mode)
        values["mode"] = mode
        for name in ("listen", "connect"):
            if name not in d:
                continue
            raw = d[name]
            if raw is None:
                raw = []
            if not isinstance(raw, list | tuple):
                raise bad(name, raw)
            endpoints: list[str] = []
            for i, endpoint in enumerate(raw):
                problem = _endpoint_problem(endpoint)
                if problem:
                    raise BusConfigError(f"{where}.{name}[{i}]: {problem}")
                if endpoint in endpoints:
                    raise BusConfigError(f"{where}.{name}[{i}]: {endpoint} is listed twice")
                endpoints.append(endpoint)
            values[name] = tuple(endpoints)
        if mode == "client":
            # A client only connects (to a zenoh router); it cannot listen.
            if values.get("listen"):
                raise BusConfigError(
                    f"{where}.listen: must be empty when {where}.mode is client "
                    "(a client connects to a router and listens nowhere)"
                )
            values["listen"] = ()
            if not values.get("connect"):
                raise BusConfigError(
                    f"{where}.connect: must list at least one router endpoint when "
                    f"{where}.mode is client"
                )
        if "linger_s" in d:
            value = d["linger_s"]
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise bad("linger_s", value)
            if not 0 <= value <= 60:
                raise bad("linger_s", value)
            values["linger_s"] = float(value)
        if "history" in d:
            value = d["history"]
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 10**6:
                raise bad("history", value)
            values["history"] = value
        return cls(**values, where=where)

    def as_client(self) -> BusConfig:
        """The config observers and senders use: connect to this one's endpoints, listen nowhere.

        A listen address on every interface (0.0.0.0, [::]) is reached through loopback.
        Applying it twice changes nothing.
        """
        targets: list[str] = []
        for endpoint in (*self.connect, *(_reachable(e) for e in self.listen)):
            if endpoint not in targets:
                targets.append(endpoint)
        return replace(self, listen=(), connect=tuple(targets))

    def zenoh_config(self) -> zenoh.Config:
        """The zenoh configuration, built key by key (never read from a file or ZENOH_CONFIG)."""
        config = zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if not self.multicast_scouting:
            # Peers wait this long for scouting answers on open; with no multicast none come.
            config.insert_json5("scouting/delay", "0")
        # Connect in the background and retry at a fixed, short period, so an observer
        # started before the robot connects within CONNECT_RETRY_MS of the robot listening.
        config.insert_json5(
            "connect/retry",
            json.dumps(
                {
                    "period_init_ms": CONNECT_RETRY_MS,
                    "period_max_ms": CONNECT_RETRY_MS,
                    "period_increase_factor": 1.0,
                }
            ),
        )
        return config


def _endpoint_problem(endpoint: Any) -> str | None:
    if not isinstance(endpoint, str):
        return f"must be an endpoint string such as tcp/127.0.0.1:7557, got {endpoint!r}"
    match = _ENDPOINT.match(endpoint)
    if not match:
        return f"{endpoint!r} is not an endpoint: expected <protocol>/<address> (tcp/HOST:PORT)"
    proto, addr = match["proto"], match["addr"]
    if proto not in _PROTOCOLS:
        return f"{endpoint!r}: protocol {proto!r} is not one of {', '.join(_PROTOCOLS)}"
    if proto in _IP_PROTOCOLS:
        host_port = _HOST_PORT.match(addr)
        if not host_port:
            return f"{endpoint!r}: address must be host:port, e.g. tcp/127.0.0.1:7557"
        port = int(host_port["port"])
        if not 1 <= port <= 65535:
            return f"{endpoint!r}: port must be in 1-65535 (others connect to this exact port)"
    return None


def _reachable(endpoint: str) -> str:
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def _open_session(config: BusConfig) -> zenoh.Session:
    try:
        return zenoh.open(config.zenoh_config())
    except zenoh.ZError as exc:
        raise BusError(_explain_open_error(str(exc), config)) from None


def _explain_open_error(text: str, config: BusConfig) -> str:
    text = re.sub(r"\s*at /\S+:\d+\.?", "", text).strip()  # drop Rust source locations
    if "listener" in text or "in use" in text.lower():
        endpoint = next((e for e in config.listen if e.split("/", 1)[-1] in text), None)
        endpoint = endpoint or ", ".join(config.listen)
        if "in use" in text.lower():
            return (
                f"{config.where}.listen: cannot listen on {endpoint}: the address is already in "
                "use (another saypick process may hold it; give each robot process its own "
                f"port in {config.where}.listen)"
            )
        return f"{config.where}.listen: cannot listen on {endpoint}: {text}"
    if "connect" in text.lower():
        return f"{config.where}.connect: cannot connect to {', '.join(config.connect)}: {text}"
    return f"cannot open the zenoh session ({config.where}): {text}"


# --- plumbing ---------------------------------------------------------------------------


class _Dispatcher:
    """One thread that runs, in arrival order, the work zenoh callbacks hand off."""

    def __init__(self, name: str) -> None:
        self._queue: queue.SimpleQueue[tuple[Callable[..., None], tuple[Any, ...]] | None] = (
            queue.SimpleQueue()
        )
        # A daemon, so a bus that was never closed cannot keep the interpreter alive.
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., None], *args: Any) -> None:
        self._queue.put((fn, args))

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            fn, args = item
            try:
                fn(*args)
            except Exception:  # a failing callback must not stop delivery of the next one
                log.exception("bus callback %s failed", getattr(fn, "__qualname__", fn))

    def stop(self, timeout_s: float = 2.0) -> None:
        """Run what is queued, then end; never joins from its own thread."""
        self._queue.put(None)
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)


_OPEN: weakref.WeakSet[Any] = weakref.WeakSet()


@atexit.register
def _close_forgotten() -> None:
    # A session left open can hang the interpreter at exit.
    for bus in list(_OPEN):
        try:
            bus.close()
        except Exception:
            log.debug("closing a forgotten bus at exit failed", exc_info=True)


def _sample_parts(sample: zenoh.Sample) -> tuple[bytes, str, str, str | None, bool]:
    """Copy out what we need while still in the zenoh callback.

    The attachment of a transition names the publishing session (one run of a robot).
    """
    attachment = sample.attachment
    source = None
    if attachment is not None:
        try:
            source = attachment.to_bytes().decode("ascii") or None
        except UnicodeDecodeError:
            source = None
    return (
        sample.payload.to_bytes(),
        str(sample.encoding),
        str(sample.key_expr),
        source,
        sample.kind == zenoh.SampleKind.PUT,
    )


def _on_alive(
    stream: Any, payload: bytes, encoding: str, key_expr: str, source: str | None, put: bool
) -> None:
    if put:
        stream.robot_appeared(_robot_of(key_expr))


def _robot_of(key_expr: str) -> str:
    parts = key_expr.split("/")
    return parts[1] if len(parts) > 2 else ""


# --- the robot side ---------------------------------------------------------------------


class EventBus:
    """A robot process's bus: publishes its events, serves its machine, takes instructions.

    Open it in the process that uses it (after any fork; use the spawn start method) and
    close it explicitly or with `with`.
    """

    def __init__(self, config: BusConfig, robot_id: str) -> None:
        check_robot_id(robot_id)
        if not config.enabled:
            raise BusError(f"{config.where}.enabled is false: this configuration has no bus")
        self.config = config
        self.robot_id = robot_id
        self._pid = os.getpid()
        self._lock = threading.RLock()
        self._closing = False
        self._closed = False
        self._last_seq: int | None = None
        self._history: deque[tuple[int, bytes]] = deque(maxlen=config.history)
        self._callbacks: list[Callable[[InstructionMessage], None]] = []
        self._instruction_sub: Any = None
        self._machine_queryable: Any = None
        self._machine_payload: bytes | None = None
        self._session = _open_session(config)
        self._opened_at = time.monotonic()
        self._source = str(self._session.zid())  # names this run to observers
        # Queries (history, machine) are answered apart from user callbacks, so a slow
        # instruction callback cannot hold up an observer catching up.
        self._service = _Dispatcher(f"saypick-bus-{robot_id}-service")
        self._inbound = _Dispatcher(f"saypick-bus-{robot_id}-instructions")
        try:
            self._state_pub = self._session.declare_publisher(
                key(robot_id, "state"),
                encoding=JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            # Declared before the token: whoever sees us alive can fetch what we published.
            self._history_queryable = self._session.declare_queryable(
                key(robot_id, "state"),
                lambda query: self._service.submit(self._answer_history, query),
            )
            self._dialogue_pub = self._cached_publisher("dialogue")
            self._perception_pub = self._cached_publisher("perception")
            self._alive = self._session.liveliness().declare_token(key(robot_id, "alive"))
        except BaseException:
            self._session.close()
            self._service.stop()
            self._inbound.stop()
            raise
        _OPEN.add(self)
        log.debug("bus of %s listening on %s", robot_id, ", ".join(config.listen) or "nothing")

    def _cached_publisher(self, channel: str) -> zext.AdvancedPublisher:
        # zenoh.ext subscribers with history get the last SIDE_CACHE samples on joining.
        return zext.declare_advanced_publisher(
            self._session,
            key(self.robot_id, channel),
            encoding=JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            cache=zext.CacheConfig(SIDE_CACHE),
            # Sequence numbers order the cache (the alternative, timestamps, needs
            # zenoh's timestamping turned on).
            sample_miss_detection=zext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=None),
            publisher_detection=True,
        )

    # context manager -------------------------------------------------------------------
    def __enter__(self) -> EventBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        """The process's one zenoh session, for extensions that need other keys. Do not close."""
        return self._session

    # publishing ------------------------------------------------------------------------
    def publish_state(self, event: Mapping[str, Any]) -> dict[str, Any]:
        """Publish one transition; `schema` and `robot` are filled in when absent.

        `seq` numbers this bus's transitions 1, 2, 3, ... (a skipped number shows up at
        observers as a gap). Raises MessageError (a ValueError) for an event that breaks
        the state schema or whose `seq` is not above the last one.
        """
        msg = self._complete(event, "state")
        msg.setdefault("reason", None)
        _raise_invalid("state event", messages.check_state(msg))
        with self._lock:
            self._check_usable()
            floor = 0 if self._last_seq is None else self._last_seq
            if msg["seq"] <= floor:
                raise MessageError(
                    f"state event: field 'seq' must be above {floor} (a bus numbers its "
                    f"transitions 1, 2, 3, ...), got {msg['seq']}"
                )
            payload = messages.encode(msg)
            self._history.append((msg["seq"], payload))
            self._state_pub.put(payload, attachment=self._source)
            self._last_seq = msg["seq"]
        return msg

    def publish_dialogue(self, event: Mapping[str, Any]) -> dict[str, Any]:
        """Publish what was heard (role operator, kind heard) or said/asked (role robot)."""
        msg = self._complete(event, "dialogue")
        _raise_invalid("dialogue event", messages.check_dialogue(msg))
        with self._lock:
            self._check_usable()
            self._dialogue_pub.put(messages.encode(msg))
        return msg

    def publish_perception(self, event: Mapping[str, Any]) -> dict[str, Any]:
        """Publish one grounding: detections with box, objectness and score, and the boxes'."""
        msg = self._complete(event, "perception")
        _raise_invalid("perception event", messages.check_perception(msg))
        with self._lock:
            self._check_usable()
            self._perception_pub.put(messages.encode(msg))
        return msg

    def _complete(self, event: Mapping[str, Any], channel: str) -> dict[str, Any]:
        msg = {"schema": messages.SCHEMA_VERSION, "robot": self.robot_id, **event}
        if msg["robot"] != self.robot_id:
            raise MessageError(
                f"{channel} event: field 'robot' is {msg['robot']!r} but this bus publishes "
                f"for {self.robot_id!r}"
            )
        return msg

    def _check_usable(self) -> None:
        if os.getpid() != self._pid:
            raise BusError(
                "a zenoh session cannot cross a fork: open the EventBus in the process that "
                "uses it (multiprocessing start method 'spawn')"
            )
        if self._closing:
            raise BusError(f"the bus of robot {self.robot_id!r} is closed")

    def _answer_history(self, query: zenoh.Query) -> None:
        """Reply with each transition after `?after=N`, as published, oldest first."""
        try:
            after_text = query.parameters.get("after") or "0"
            after = int(after_text) if after_text.isdigit() else 0
            with self._lock:
                backlog = [payload for seq, payload in self._history if seq > after]
            for payload in backlog:
                query.reply(
                    key(self.robot_id, "state"), payload, encoding=JSON, attachment=self._source
                )
        except zenoh.ZError as exc:
            log.debug("could not answer a history query: %s", exc)
        finally:
            query.drop()

    # the machine queryable -------------------------------------------------------------
    def serve_machine(self, structure: Mapping[str, Any]) -> str:
        """Answer queries on saypick/<robot>/machine with the structure; returns its checksum.

        Calling it again replaces the structure served.
        """
        reply = messages.machine_reply(self.robot_id, structure)
        with self._lock:
            self._check_usable()
            self._machine_payload = messages.encode(reply)
            if self._machine_queryable is None:
                self._machine_queryable = self._session.declare_queryable(
                    key(self.robot_id, "machine"),
                    lambda query: self._service.submit(self._answer_machine, query),
                )
        return reply["checksum"]

    def _answer_machine(self, query: zenoh.Query) -> None:
        try:
            if self._machine_payload is not None and not self._closed:
                query.reply(key(self.robot_id, "machine"), self._machine_payload, encoding=JSON)
        except zenoh.ZError as exc:
            log.debug("could not answer a machine query: %s", exc)
        finally:
            query.drop()

    # inbound instructions --------------------------------------------------------------
    def on_instruction(self, callback: Callable[[InstructionMessage], None]) -> None:
        """Call `callback` (on the bus's instruction thread) with every valid instruction.

        Malformed messages are logged on logger "saypick.bus" and dropped. Keep the
        callback short: hand work to the machine rather than doing it there.
        """
        with self._lock:
            self._check_usable()
            self._callbacks.append(callback)
            if self._instruction_sub is None:
                self._instruction_sub = self._session.declare_subscriber(
                    key(self.robot_id, "instruction"),
                    lambda sample: self._inbound.submit(
                        self._handle_instruction, *_sample_parts(sample)
                    ),
                )

    def _handle_instruction(
        self, payload: bytes, encoding: str, key_expr: str, source: str | None, put: bool
    ) -> None:
        if not put:
            log.warning("ignored a delete on %s: instructions are puts", key_expr)
            return
        try:
            message = messages.parse_instruction(payload, encoding)
        except MessageError as exc:
            log.warning("ignored a malformed message on %s: %s", key_expr, exc)
            return
        for callback in list(self._callbacks):
            try:
                callback(message)
            except Exception:  # one failing callback must not starve the others
                log.exception("instruction callback %s failed", _name(callback))

    # closing ---------------------------------------------------------------------------
    def close(self) -> None:
        """Let observers catch up, then close the session. Safe to call twice."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
        if os.getpid() != self._pid:
            return  # a forked child must not touch its parent's session
        _OPEN.discard(self)
        try:
            self._linger()
        finally:
            if self._instruction_sub is not None:
                _quietly(self._instruction_sub.undeclare)
            self._inbound.stop()
            self._closed = True
            _quietly(self._alive.undeclare)
            self._session.close()
            self._service.stop()

    def _linger(self) -> None:
        """Wait until every observer we can reach has the last transition we published.

        An observer started before us connects within CONNECT_RETRY_MS of our listening,
        so a run shorter than `linger_s` first stays up that long; then we ask each
        observer (queryable saypick/@observers/*) how far it got, which also tells it
        what to fetch if it is behind.
        """
        if self._last_seq is None:
            return
        wait = self._opened_at + self.config.linger_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        selector = (
            f"{OBSERVERS}/*?robot={self.robot_id};source={self._source};last={self._last_seq}"
        )
        deadline = time.monotonic() + ACK_TIMEOUT_S
        while True:
            behind = self._observers_behind(selector, deadline)
            if not behind:
                return
            if time.monotonic() >= deadline:
                log.warning(
                    "closing the bus of %s while %d observer(s) lack transitions up to #%d: %s",
                    self.robot_id,
                    len(behind),
                    self._last_seq,
                    ", ".join(behind),
                )
                return
            time.sleep(0.02)

    def _observers_behind(self, selector: str, deadline: float) -> list[str]:
        assert self._last_seq is not None
        timeout = max(0.05, min(1.0, deadline - time.monotonic()))
        behind = []
        try:
            for reply in self._session.get(selector, timeout=timeout):
                sample = reply.ok
                if sample is None:
                    continue
                try:
                    ack = messages.decode(sample.payload.to_bytes(), str(sample.encoding))
                except MessageError as exc:
                    log.debug("ignored an observer's acknowledgement: %s", exc)
                    continue
                if messages.check_ack(ack) or ack["source"] != self._source:
                    continue
                if ack["seq"] < self._last_seq:
                    behind.append(f"{sample.key_expr} (at #{ack['seq']})")
        except zenoh.ZError as exc:
            log.debug("asking observers for acknowledgements failed: %s", exc)
        return behind


def _quietly(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except zenoh.ZError as exc:
        log.debug("%s: %s", _name(fn), exc)


def _name(fn: Any) -> str:
    return str(getattr(fn, "__qualname__", fn))


def _raise_invalid(what: str, problem: str | None) -> None:
    if problem:
        raise MessageError(f"{what}: {problem}")


# --- the observer / sender side ----------------------------------------------------------


@dataclass(frozen=True)
class ReceivedState:
    """A validated transition as received: the parsed message and the exact text sent."""

    robot: str
    message: dict[str, Any]
    raw: str
    source: str | None  # the publishing session (one run of the robot)


@dataclass
class _Run:
    """What one subscription knows of one publishing session."""

    robot: str
    next: int | None = None  # the next seq to deliver; None until the first fetch is done
    pending: dict[int, tuple[dict[str, Any], str]] = field(default_factory=dict)
    fetching: bool = False
    tries: int = 0  # fetches in a row that did not close the gap ahead


class _StateStream:
    """Delivers one subscription's transitions in seq order, each run from its #1.

    Live samples wait here until they are next in line; what is missing (published before
    we connected, or before our subscription reached the robot) is fetched from the
    robot's history queryable. Runs only on the client's dispatcher thread.
    """

    MAX_TRIES = 3

    def __init__(
        self, client: BusClient, robot: str | None, callback: Callable[[ReceivedState], None]
    ) -> None:
        self.client = client
        self.robot = robot
        self.callback = callback
        self.runs: dict[str, _Run] = {}
        self.discovering: set[str] = set()

    def watches(self, robot: str) -> bool:
        return self.robot is None or self.robot == robot

    def sample(
        self,
        payload: bytes,
        encoding: str,
        key_expr: str,
        source: str | None,
        put: bool,
        fetched: bool = False,
    ) -> None:
        parsed = _parse_state(payload, encoding, key_expr) if put else None
        if parsed is None:
            return
        robot, msg, raw = parsed
        if not self.watches(robot):
            return
        if source is None:  # not from an EventBus: nothing to order it by
            self.callback(ReceivedState(robot, msg, raw, None))
            return
        run = self.runs.setdefault(source, _Run(robot))
        seq = msg["seq"]
        if run.next is not None and seq < run.next:
            return  # already delivered
        run.pending.setdefault(seq, (msg, raw))
        if fetched:
            return  # settled when the fetch is done
        if run.next is None:
            self._fetch(robot, 0, source)
            return
        self._flush(source, run)
        if run.pending:
            self._fetch(robot, run.next - 1, source)

    def robot_appeared(self, robot: str) -> None:
        """A robot's token appeared: fetch what it published before we could hear it."""
        if self.watches(robot) and robot not in self.discovering:
            self.discovering.add(robot)
            self._fetch(robot, 0, None)

    def acknowledge(self, robot: str, source: str, last: int) -> int | None:
        """How far this subscription got in a run; fetches the rest if behind."""
        if not self.watches(robot):
            return None
        run = self.runs.setdefault(source, _Run(robot))
        delivered = 0 if run.next is None else run.next - 1
        if delivered < last:
            self._fetch(robot, delivered, source)
        return delivered

    def _fetch(self, robot: str, after: int, source: str | None) -> None:
        run = self.runs.get(source) if source is not None else None
        if run is not None:
            if run.fetching:
                return
            run.fetching = True
        self.client._fetch_history(self, robot, after, source)

    def fetched(self, robot: str, source: str | None) -> None:
        if source is None:
            self.discovering.discard(robot)
        else:
            self.runs[source].fetching = False
        for name, run in self.runs.items():
            if run.robot == robot and not run.fetching and run.pending:
                self._settle(name, run)

    def _settle(self, source: str, run: _Run) -> None:
        first = min(run.pending)
        if run.next is None:
            if first > 1 and run.tries < self.MAX_TRIES:
                run.tries += 1
                self._fetch(run.robot, 0, source)
                return
            if first > 1:
                log.warning(
                    "[%s] transitions #1-#%d of this run are no longer kept by the robot",
                    run.robot,
                    first - 1,
                )
            run.next = first
        self._flush(source, run)
        if run.pending:
            if run.tries < self.MAX_TRIES:
                run.tries += 1
                self._fetch(run.robot, run.next - 1, source)
                return
            first = min(run.pending)
            log.warning("[%s] transitions #%d-#%d are missing", run.robot, run.next, first - 1)
            run.next = first
            self._flush(source, run)

    def _flush(self, source: str, run: _Run) -> None:
        assert run.next is not None
        while run.next in run.pending:
            msg, raw = run.pending.pop(run.next)
            run.next += 1
            run.tries = 0
            self.callback(ReceivedState(run.robot, msg, raw, source))


def _parse_state(
    payload: bytes, encoding: str, key_expr: str
) -> tuple[str, dict[str, Any], str] | None:
    try:
        raw = messages.decode_text(payload, encoding)
        msg = messages.load_object(raw)
    except MessageError as exc:
        log.warning("ignored a malformed message on %s: %s", key_expr, exc)
        return None
    robot = _robot_of(key_expr)
    problem = messages.check_state(msg)
    if not problem and msg["robot"] != robot:
        problem = f"field 'robot' is {msg['robot']!r} but the message came on {key_expr}"
    if problem:
        log.warning("ignored a malformed message on %s: %s", key_expr, problem)
        return None
    return robot, msg, raw


class BusClient:
    """A process that watches robots or sends them instructions; it listens nowhere."""

    def __init__(self, config: BusConfig) -> None:
        if not config.enabled:
            raise BusError(f"{config.where}.enabled is false: this configuration has no bus")
        self.config = config.as_client()
        self._pid = os.getpid()
        self._lock = threading.RLock()
        self._closed = False
        self._entities: list[Any] = []
        self._streams: list[_StateStream] = []
        self._ack_queryable: Any = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._session = _open_session(self.config)
        self._zid = str(self._session.zid())
        self._dispatcher = _Dispatcher("saypick-bus-client")
        _OPEN.add(self)

    def __enter__(self) -> BusClient:
        return self

    @property
    def session(self) -> zenoh.Session:
        """The process's one zenoh session, for extensions that need other keys. Do not close."""
        return self._session

    def __exit__(self, *exc: object) -> None:
        self.close()

    # watching --------------------------------------------------------------------------
    def subscribe_states(
        self, callback: Callable[[ReceivedState], None], robot: str | None = None
    ) -> None:
        """Call `callback` with each valid transition of one robot (or all), in order.

        Each run is delivered from its first transition, even those published before this
        client connected, with no seq skipped (as long as the robot keeps them: the last
        `bus.history`). The callback runs on the client's dispatcher thread.
        """
        if robot is not None:
            check_robot_id(robot)
        stream = _StateStream(self, robot, callback)
        submit = self._dispatcher.submit
        with self._lock:
            self._check_usable()
            if self._ack_queryable is None:
                # Declared before the subscriber: a robot that sees our subscription also
                # sees where to ask how far we got.
                self._ack_queryable = self._session.declare_queryable(
                    f"{OBSERVERS}/{self._zid}", lambda query: submit(self._answer_ack, query)
                )
                self._entities.append(self._ack_queryable)
            self._streams.append(stream)
            self._entities.append(
                self._session.declare_subscriber(
                    key(robot or "*", "state"),
                    lambda sample: submit(stream.sample, *_sample_parts(sample)),
                )
            )
            self._entities.append(
                self._session.liveliness().declare_subscriber(
                    key(robot or "*", "alive"),
                    lambda sample: submit(_on_alive, stream, *_sample_parts(sample)),
                    history=True,
                )
            )

    def _fetch_history(
        self, stream: _StateStream, robot: str, after: int, source: str | None
    ) -> None:
        submit = self._dispatcher.submit

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                submit(stream.sample, *_sample_parts(reply.ok), True)

        try:
            self._session.get(
                f"{key(robot, 'state')}?after={after}",
                zenoh.handlers.Callback(on_reply, lambda: submit(stream.fetched, robot, source)),
                consolidation=zenoh.ConsolidationMode.NONE,  # every reply shares one key
                timeout=FETCH_TIMEOUT_S,
            )
        except zenoh.ZError as exc:
            log.debug("fetching the history of %s failed: %s", robot, exc)
            submit(stream.fetched, robot, source)

    def _answer_ack(self, query: zenoh.Query) -> None:
        try:
            robot = query.parameters.get("robot") or ""
            source = query.parameters.get("source") or ""
            last_text = query.parameters.get("last") or "0"
            last = int(last_text) if last_text.isdigit() else 0
            reached = [s.acknowledge(robot, source, last) for s in self._streams]
            reached = [r for r in reached if r is not None]
            if reached and source and not self._closed:
                ack = messages.ack_reply(source, min(reached))
                query.reply(f"{OBSERVERS}/{self._zid}", messages.encode(ack), encoding=JSON)
        except zenoh.ZError as exc:
            log.debug("could not acknowledge: %s", exc)
        finally:
            query.drop()

    def subscribe_alive(
        self, callback: Callable[[str, bool], None], robot: str | None = None
    ) -> None:
        """Call `callback(robot, alive)` when a robot process appears or goes away."""
        if robot is not None:
            check_robot_id(robot)
        with self._lock:
            self._check_usable()
            subscriber = self._session.liveliness().declare_subscriber(
                key(robot or "*", "alive"),
                lambda sample: self._dispatcher.submit(
                    callback,
                    _robot_of(str(sample.key_expr)),
                    sample.kind == zenoh.SampleKind.PUT,
                ),
                history=True,
            )
            self._entities.append(subscriber)

    # asking ----------------------------------------------------------------------------
    def send_instruction(
        self,
        robot: str,
        text: str | None = None,
        abort: bool = False,
        timeout_s: float = 5.0,
    ) -> None:
        """Send an instruction (or an abort) to a robot, once it is listening for them.

        Raises BusError when no robot takes instructions within `timeout_s`, and
        MessageError for an empty message.
        """
        check_robot_id(robot)
        payload = messages.encode(messages.instruction_message(text=text, abort=abort))
        with self._lock:
            self._check_usable()
            publisher = self._publishers.get(robot)
            if publisher is None:
                publisher = self._session.declare_publisher(
                    key(robot, "instruction"),
                    encoding=JSON,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
                self._publishers[robot] = publisher
                self._entities.append(publisher)
        # A put before the robot's subscriber is known would go nowhere.
        deadline = time.monotonic() + timeout_s
        while not publisher.matching_status.matching:
            if time.monotonic() >= deadline:
                raise BusError(
                    f"no robot {robot!r} takes instructions on {key(robot, 'instruction')} "
                    f"(waited {timeout_s:g} s; is `saypick serve` running, and does "
                    f"{self.config.where} reach it: {', '.join(self.config.connect) or 'nothing'}?)"
                )
            time.sleep(0.01)
        publisher.put(payload)

    def query_machine(self, robot: str, timeout_s: float = 5.0) -> dict[str, Any]:
        """The robot's machine reply (schema, robot, checksum, structure), checksum verified."""
        check_robot_id(robot)
        self._check_usable()
        selector = key(robot, "machine")
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BusError(
                    f"no robot {robot!r} answered on {selector} within {timeout_s:g} s "
                    f"(tried {', '.join(self.config.connect) or 'nothing'})"
                )
            for reply in self._session.get(selector, timeout=min(remaining, 1.0)):
                sample = reply.ok
                if sample is None:
                    continue
                try:
                    msg = messages.decode(sample.payload.to_bytes(), str(sample.encoding))
                except MessageError as exc:
                    log.warning("ignored a malformed reply on %s: %s", selector, exc)
                    continue
                problem = messages.check_machine_reply(msg)
                if problem:
                    log.warning("ignored a malformed reply on %s: %s", selector, problem)
                    continue
                return msg
            time.sleep(0.05)  # not connected yet, or no machine served yet

    # closing ---------------------------------------------------------------------------
    def _check_usable(self) -> None:
        if os.getpid() != self._pid:
            raise BusError("a zenoh session cannot cross a fork: open the BusClient in the child")
        if self._closed:
            raise BusError("the bus client is closed")

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if os.getpid() != self._pid:
            return
        _OPEN.discard(self)
        for entity in reversed(self._entities):
            _quietly(entity.undeclare)
        self._dispatcher.stop()
        self._session.close()


# --- commands ---------------------------------------------------------------------------


def send_instruction(
    config: BusConfig,
    robot: str,
    text: str | None = None,
    abort: bool = False,
    timeout_s: float = 5.0,
) -> None:
    """Open a client, send one instruction or abort to `robot`, close (flushing it)."""
    with BusClient(config) as client:
        client.send_instruction(robot, text=text, abort=abort, timeout_s=timeout_s)


def query_machine(config: BusConfig, robot: str, timeout_s: float = 5.0) -> dict[str, Any]:
    with BusClient(config) as client:
        return client.query_machine(robot, timeout_s=timeout_s)


def format_state(msg: Mapping[str, Any]) -> str:
    """`[sim-1] #12 ep3 plan -> pick (planned): reason`."""
    line = (
        f"[{msg['robot']}] #{msg['seq']} ep{msg['episode']} "
        f"{msg['from']} -> {msg['to']} ({msg['trigger']})"
    )
    return f"{line}: {msg['reason']}" if msg.get("reason") else line


def observe(
    config: BusConfig,
    robot: str | None = None,
    as_json: bool = False,
    out: TextIO | None = None,
    stop: threading.Event | None = None,
    max_events: int | None = None,
    timeout_s: float | None = None,
) -> int:
    """Print transitions of one robot (or all) live until stopped; returns an exit code.

    With `as_json`, each transition is one line holding the payload exactly as sent.
    Otherwise a readable line per transition, plus robots appearing and going away.
    Ends with 0 on Ctrl-C, `stop`, or after `max_events` transitions; `timeout_s` bounds
    the wait, and ends with 1 when it runs out before `max_events` were seen. Lines go
    to `out` (default: sys.stdout at the time of the call).
    """
    out = sys.stdout if out is None else out
    if robot is not None:
        check_robot_id(robot)
    events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    seen = 0
    try:
        with BusClient(config) as client:
            if not as_json:
                client.subscribe_alive(lambda r, alive: events.put(("alive", (r, alive))), robot)
            client.subscribe_states(lambda state: events.put(("state", state)), robot)
            log.info(
                "observing %s via %s",
                key(robot or "*", "state"),
                ", ".join(client.config.connect) or "nothing",
            )
            while True:
                if stop is not None and stop.is_set():
                    return 0
                if max_events is not None and seen >= max_events:
                    return 0
                wait = 0.1
                if deadline is not None:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return 1 if max_events is not None else 0
                    wait = min(wait, left)
                try:
                    kind, item = events.get(timeout=wait)
                except queue.Empty:
                    continue
                if kind == "alive":
                    name, alive = item
                    print(f"[{name}] {'appeared' if alive else 'gone'}", file=out, flush=True)
                    continue
                state: ReceivedState = item
                print(state.raw if as_json else format_state(state.message), file=out, flush=True)
                seen += 1
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:  # `saypick observe | head` closed the pipe: a normal end
        return 0
