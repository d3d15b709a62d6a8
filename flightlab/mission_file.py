"""Reading a mission file that may be hostile: bounded in size, in nesting and in values.

A mission file is read only if it is a regular file of at most :data:`MAX_MISSION_BYTES`, by a
YAML loader that rejects aliases, duplicate keys and nesting deeper than :data:`MAX_YAML_DEPTH`,
so a bad file fails in milliseconds and small memory. Every failure is a
:class:`~flightlab.errors.ConfigError` naming the file; :func:`flightlab.mission.load_mission`
validates what this returns.

Example::

    data = read_mission_file(Path("missions/connectivity.yaml"))   # plain dicts and lists
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

import yaml
from yaml.composer import ComposerError
from yaml.constructor import ConstructorError
from yaml.parser import ParserError
from yaml.scanner import ScannerError

from flightlab.config import short_repr, short_text
from flightlab.errors import ConfigError

#: The largest mission file read, bytes: the shipped ones are about 2 KB, 1000 obstacles 40 KB;
#: PyYAML (pure Python) takes about 0.4 s for 256 KiB of the slowest text (one plain scalar).
MAX_MISSION_BYTES = 256 * 1024
#: The deepest nesting of lists and mappings in a mission file (the schema needs 5).
MAX_YAML_DEPTH = 64
#: The most values (scalars, lists, mappings, keys included) in a mission file: a shipped one
#: has about 200, 64 agents and 1000 obstacles about 8000. PyYAML composes about 30,000 a
#: second, and stops at the limit (its scanner and parser are lazy): a file of ``[0, 0, 0, ...``
#: fails in about 0.6 s, not the 3 s that parsing all of it would take.
MAX_YAML_NODES = 20_000


class _MissionLoader(yaml.SafeLoader):
    """YAML's safe loader, bounded: no aliases (an alias bomb expands to gigabytes from a
    kilobyte), no duplicate keys (the last one would silently win), nesting at most
    :data:`MAX_YAML_DEPTH` deep (PyYAML composes recursively), at most :data:`MAX_YAML_NODES`
    values (parsing stops there: the scanner and parser are lazy), values it cannot construct (a
    5000-digit integer, the 13th month) reported at their line."""

    def __init__(self, stream: str, kind: str = "mission file") -> None:
        super().__init__(stream)
        self.kind = kind
        self._depth = 0
        self._nodes = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise ComposerError(
                None,
                None,
                f"alias *{short_text(event.anchor, 40)}: aliases are not allowed in a "
                f"{self.kind}; write the value out",
                event.start_mark,
            )
        if self._depth >= MAX_YAML_DEPTH:
            raise ComposerError(
                None,
                None,
                f"nested more than {MAX_YAML_DEPTH} lists or mappings deep; flatten it",
                self.peek_event().start_mark,
            )
        self._nodes += 1
        if self._nodes > MAX_YAML_NODES:
            raise ComposerError(
                None,
                None,
                f"more than {MAX_YAML_NODES} values (a mission has a few hundred, a sweep "
                "fewer); shorten it",
                self.peek_event().start_mark,
            )
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_object(self, node: Any, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except (ValueError, OverflowError) as err:
            raise ConstructorError(
                None, None, f"cannot read this value ({short_text(str(err))})", node.start_mark
            ) from None

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.setdefault(key, key_node.start_mark)
                except TypeError:
                    continue  # an unhashable key: the base class reports it
                if first is not key_node.start_mark:
                    raise ConstructorError(
                        None,
                        None,
                        f"duplicate key {short_repr(key, 40)} (first at line {first.line + 1}); "
                        "keep one",
                        key_node.start_mark,
                    )
        return super().construct_mapping(node, deep)


def _file_kind(mode: int) -> str | None:
    """What a non-regular file is, in words (``None`` for a regular file)."""
    for test, kind in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a named pipe (FIFO)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return kind
    return None if stat.S_ISREG(mode) else "not a regular file"


def _read_mission_text(p: Path, kind: str = "mission file") -> str:
    """The text of a mission file (or another ``kind`` of flightlab YAML file): a regular file of
    at most MAX_MISSION_BYTES, UTF-8.

    Never blocks: what ``p`` is (a FIFO, a device, a directory) is checked before it is opened,
    and again on the open file (O_NONBLOCK), in case it was swapped in between.
    """
    src = str(p)

    def fail(problem: str) -> ConfigError:
        return ConfigError("", problem, src)

    def check(st: os.stat_result) -> None:
        what = _file_kind(st.st_mode)
        if what:
            raise fail(f"is {what}, not a {kind}; give the path of a YAML file")
        if st.st_size > MAX_MISSION_BYTES:
            raise fail(
                f"is {st.st_size} bytes, above the limit of {MAX_MISSION_BYTES} bytes "
                f"({MAX_MISSION_BYTES // 1024} KiB) for a {kind}; a mission is a few "
                "kilobytes of YAML"
            )

    try:
        check(os.stat(p))
        flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
        with os.fdopen(os.open(p, flags), "rb") as fh:
            check(os.fstat(fh.fileno()))
            raw = fh.read(MAX_MISSION_BYTES + 1)
    except FileNotFoundError:
        raise fail(f"{kind} not found; check the path ({p})") from None
    except (OSError, ValueError) as err:
        reason = getattr(err, "strerror", None) or str(err)
        raise fail(f"cannot read the file ({reason}); check the path and its permissions") from None
    if len(raw) > MAX_MISSION_BYTES:
        raise fail(
            f"is more than {MAX_MISSION_BYTES} bytes ({MAX_MISSION_BYTES // 1024} KiB), the limit "
            f"for a {kind}"
        )
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise fail(f"is not UTF-8 text (byte {err.start}); save it as UTF-8") from None


def read_mission_file(p: Path, kind: str = "mission file") -> Any:
    """The plain data (dicts, lists, scalars) of the mission file at ``p``, not yet validated
    (``kind``: what the file is, in messages: a sweep file is read the same way)."""
    text = _read_mission_text(p, kind)
    loader = _MissionLoader(text, kind)
    try:
        return loader.get_single_data()
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        context, problem = getattr(err, "context", None), getattr(err, "problem", None)
        problem = short_text(", ".join(filter(None, (context, problem))) or str(err), 200)
        label = (
            "YAML syntax error" if isinstance(err, (ScannerError, ParserError)) else "YAML error"
        )
        raise ConfigError("", f"{label}{where}: {problem}", str(p)) from None
    finally:
        loader.dispose()
