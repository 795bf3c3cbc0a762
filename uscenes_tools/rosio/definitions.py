"""Message decoders from the definitions a log carries, with the standard stores as fallback.

A log is decoded with its own definitions wherever it has them: MCAP schema records, rosbag2's
``message_definitions`` table (since Iron), ROS 1 connection headers. Only a type the log does
not define falls back to the standard store of its ROS version (Humble, Noetic). A type that
neither defines, or whose definition does not parse (rosbag2 stores a service event's schema
as ``.srv`` text), gets no decoder: its messages are counted as not decoded, with that cause,
and never end in a traceback.

Before the standard store, a user's own definitions are tried (``ReaderOptions.msg_paths``:
``<package>/msg/*.msg`` and ``<package>/srv/*.srv`` files). A service's ``.srv`` text, as
rosbag2 stores it for service-event topics, becomes its ``_Request``, ``_Response`` and
``_Event`` types, as rosidl generates them.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rosbags.serde import SerdeError
from rosbags.typesys import (
    Stores,
    TypesysError,
    get_types_from_idl,
    get_types_from_msg,
    get_typestore,
)
from rosbags.typesys.store import Typestore

from ._ros import typestore

_IDL_SEPARATOR = "=" * 80 + "\n"
NO_DEFINITION = "not decoded (no definition)"
BAD_DEFINITION = "not decoded (definition does not parse)"


class DefinitionError(Exception):
    """A type without a usable definition; ``cause`` is ``NO_DEFINITION`` or ``BAD_DEFINITION``."""

    def __init__(self, cause: str, detail: str) -> None:
        super().__init__(detail)
        self.cause = cause


@dataclass(frozen=True)
class Definition:
    """A message definition as a log carries it."""

    msgtype: str  # ROS 2 form, e.g. "sensor_msgs/msg/PointCloud2"
    encoding: str  # "ros2msg", "ros2idl" or "ros1msg"
    text: str


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/PointCloud2`` (ROS 1) -> ``sensor_msgs/msg/PointCloud2``."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


# service_msgs/msg/ServiceEventInfo (Iron and later), the header of every service event.
_SERVICE_EVENT_INFO = ("service_msgs/msg/ServiceEventInfo",
                       "uint8 event_type\nbuiltin_interfaces/Time stamp\nchar[16] client_gid\n"
                       "int64 sequence_number\n")
_EVENT_SUFFIX = "_Event"


def decoder(msgtype: str, serialization: str, definition: Definition | None,
            msg_paths: Sequence[Path] = ()) -> Callable[[bytes], Any]:
    """A function bytes -> message of ``msgtype``; raises ``DefinitionError`` when there is none.

    ``serialization`` is "cdr" (ROS 2) or "ros1". ``definition`` is the log's own (an empty
    text is a message without fields); where it does not parse or does not fit, the
    ``msg_paths`` files (ROS 2) or the standard store of the ROS version take over.
    """
    name = normalize_msgtype(msgtype)
    standard = _standard_decoder(name, serialization, msg_paths)
    if definition is None:
        if standard is None:
            raise DefinitionError(NO_DEFINITION, f"type {name} is neither defined in the log nor "
                                                 "a standard ROS message (give its package's "
                                                 ".msg files with --msg-path)")
        return standard
    try:
        own = _method(_embedded_store(name, definition.encoding, definition.text),
                      serialization, name)
    except DefinitionError as exc:
        if standard is None:
            raise
        fallback = FallbackDecoder(name, standard, None)
        fallback.note = f"{exc}; messages of {name} are decoded with the standard definition"
        return fallback
    return FallbackDecoder(name, own, standard)


def _standard_decoder(name: str, serialization: str,
                      msg_paths: Sequence[Path]) -> Callable[[bytes], Any] | None:
    """The decoder of ``name`` outside the log: the user's ``msg_paths`` (ROS 2 only: a ROS 1
    bag always carries its definitions), then the Humble or Noetic store; None if neither."""
    stores = [_local_store(tuple(msg_paths))] if msg_paths and serialization != "ros1" else []
    stores.append(typestore(1 if serialization == "ros1" else 2))
    store = next((s for s in stores if name in s.types), None)
    return _method(store, serialization, name) if store is not None else None


def decoder_or_reason(msgtype: str, serialization: str, definition: Definition | None,
                      msg_paths: Sequence[Path] = ()) -> Callable[[bytes], Any] | DefinitionError:
    """``decoder``, or the ``DefinitionError`` saying why there is none (for a reader's cache:
    a type without a definition is looked up once, its messages counted against the reason)."""
    try:
        return decoder(msgtype, serialization, definition, msg_paths)
    except DefinitionError as exc:
        return exc


def _method(store: Typestore, serialization: str, name: str) -> Callable[[bytes], Any]:
    method = store.deserialize_ros1 if serialization == "ros1" else store.deserialize_cdr
    return functools.partial(method, typename=name)


class FallbackDecoder:
    """The log's own definition first; the standard one where the log's does not fit.

    Logs have been seen whose embedded definitions do not describe their messages (rosbag2's
    own test bags hold placeholder definitions such as ``uint8 level`` for
    ``rcl_interfaces/msg/Log``). When a message does not decode with the log's definition but
    does with the standard one, the standard one is used from then on, and ``note`` says so.
    """

    def __init__(self, name: str, primary: Callable[[bytes], Any],
                 fallback: Callable[[bytes], Any] | None) -> None:
        self.name, self.primary, self.fallback = name, primary, fallback
        self.note = ""

    def __call__(self, data: bytes) -> Any:
        try:
            return self.primary(data)
        except SerdeError:
            if self.fallback is None:
                raise
            msg = self.fallback(data)  # a SerdeError here too: the bytes are bad, not the definition
            self.primary, self.fallback = self.fallback, None
            self.note = (f"the log's definition of {self.name} does not fit its messages; they "
                         "are decoded with the standard definition")
            return msg


@functools.lru_cache(maxsize=256)
def _embedded_store(name: str, encoding: str, text: str) -> Typestore:
    """A typestore holding ``name`` and its dependencies, from a log's definition text.

    Cached per definition: registering compiles code (~10 ms a type), and the scenes of a
    session carry the same definitions.
    """
    try:
        if encoding == "ros2idl":
            types: dict = {}
            for part in text.split(_IDL_SEPARATOR):
                if part.startswith("IDL: "):
                    part = part.split("\n", 1)[1]
                types.update(get_types_from_idl(part) if part.strip() else {})
        elif name.endswith(_EVENT_SUFFIX) and "/srv/" in name and _is_srv(text):
            types = service_types(name.removesuffix(_EVENT_SUFFIX), text)
        elif encoding == "ros1msg":
            types = get_types_from_msg(without_ros1_constants(text), name)
        else:  # ros2msg: the .msg text with its "MSG: pkg/Type" dependencies
            types = get_types_from_msg(text, name)
    except (TypesysError, ValueError, IndexError) as exc:
        raise DefinitionError(BAD_DEFINITION, f"the definition of {name} does not parse: "
                                              f"{exc}") from None
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(types)
        store.get_msgdef(name)  # builds the decoder now: a dependency left undefined is a KeyError
    except (KeyError, TypesysError) as exc:
        raise DefinitionError(BAD_DEFINITION, f"the definition of {name} does not define "
                                              f"type {exc}") from None
    return store


def without_ros1_constants(text: str) -> str:
    """A ROS 1 definition without its constant lines (``TYPE NAME=VALUE``).

    Constants are not on the wire, and rosbags' grammar reads ROS 1 constants spelled with
    spaces around ``=`` or in lower case (``uint8 a = 1``, as ``rostopic`` records
    ``test_roscpp_serialization/Constants``) as fields, which then fail to decode. A ROS 1
    field line never holds ``=`` (ROS 1 has no default values), so the lines that do, before
    any comment, are the constants.
    """
    def constant(line: str) -> bool:
        code = line.split("#", 1)[0]
        return "=" in code and not line.startswith(("MSG:", "=")) and code.strip("= ") != ""

    return "\n".join(line for line in text.splitlines() if not constant(line)) + "\n"


def _is_srv(text: str) -> bool:
    """Whether a schema is a ``.srv`` text (request ``---`` response) rather than a message."""
    first = text.split("\n=", 1)[0]  # dependencies follow a "====" line in ros2msg schemas
    return any(line.strip() == "---" for line in first.splitlines())


def service_types(base: str, text: str) -> dict[str, Any]:
    """The ``_Request``, ``_Response`` and ``_Event`` types of service ``base`` (e.g.
    ``test_msgs/srv/BasicTypes``) from its ``.srv`` text, as rosidl generates them."""
    own, separator, dependencies = text.partition("\n" + _IDL_SEPARATOR)
    lines = _strip_msg_header(own).splitlines()
    split = next((i for i, line in enumerate(lines) if line.strip() == "---"), None)
    if split is None:
        raise ValueError(f"the .srv text of {base} has no '---' line between request and response")
    tail = f"\n{separator}{dependencies}" if separator else "\n"
    # rosbags names every parsed type pkg/msg/Name, and resolves the event's fields so; the
    # types are registered under those names, and the event also under pkg/srv/Name_Event.
    package, short = base.split("/")[0], base.rsplit("/", 1)[1]
    prefix = f"{package}/msg/{short}"
    types: dict[str, Any] = {}
    types.update(get_types_from_msg("\n".join(lines[:split]) + tail, f"{prefix}_Request"))
    types.update(get_types_from_msg("\n".join(lines[split + 1:]) + tail, f"{prefix}_Response"))
    types.update(get_types_from_msg(_SERVICE_EVENT_INFO[1], _SERVICE_EVENT_INFO[0]))
    event = (f"service_msgs/ServiceEventInfo info\n{short}_Request[<=1] request\n"
             f"{short}_Response[<=1] response\n")
    types.update(get_types_from_msg(event, f"{prefix}{_EVENT_SUFFIX}"))
    types[f"{base}{_EVENT_SUFFIX}"] = types[f"{prefix}{_EVENT_SUFFIX}"]
    return types


def _strip_msg_header(text: str) -> str:
    """A schema may start with its own ``MSG: pkg/srv/X_Event`` line; the fields follow it."""
    lines = text.splitlines(keepends=True)
    return "".join(lines[1:]) if lines and lines[0].startswith("MSG: ") else text


@functools.lru_cache(maxsize=16)
def _local_store(msg_paths: tuple[Path, ...]) -> Typestore:
    """The Humble store plus every ``<package>/msg/*.msg`` and ``<package>/srv/*.srv`` of
    ``msg_paths`` (a bad file is skipped here; its type then has no definition)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for root in msg_paths:
        for path in sorted(Path(root).glob("*/msg/*.msg")):
            try:
                types.update(get_types_from_msg(path.read_text(), f"{path.parts[-3]}/msg/{path.stem}"))
            except (TypesysError, OSError, UnicodeDecodeError):
                continue
        for path in sorted(Path(root).glob("*/srv/*.srv")):
            try:
                types.update(service_types(f"{path.parts[-3]}/srv/{path.stem}", path.read_text()))
            except (TypesysError, ValueError, OSError, UnicodeDecodeError):
                continue
    store.register({k: v for k, v in types.items() if k not in store.types})
    return store
