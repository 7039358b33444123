"""Reading user files with limits: regular files only, a size bound, and YAML with bounded depth and size.

Scenario files, `--set` values and graph edge lists come from users; a hostile or broken one must give one
line and exit 2 within a second, not hang or exhaust memory. The limits (far above what a scenario needs:
the built-ins are about 3 KB, 60 values deep 4):

* `MAX_FILE_BYTES`: a file is read only if it is a regular file (not a FIFO, socket or device, which can block
  or never end) of at most this many bytes;
* `MAX_YAML_DEPTH`: nesting of lists and mappings;
* `MAX_YAML_NODES`: values in one document (every scalar, list, mapping and alias counts);
* `MAX_YAML_ALIASES`: aliases (``*name``) in one document. An alias does not copy what it refers to, so a
  "billion laughs" tree costs no memory to load, but anything that walks it pays for every expansion; the
  package never walks raw values without a bound (error messages render at most a few dozen characters of a
  value, see `scenario.schema.show`), and this limit keeps such documents out altogether.

The document is first scanned by libyaml (C) event by event, which stops at the first limit crossed without
building anything; only a document within the limits is then built (C parser, Python constructor).
"""

from __future__ import annotations

import os
import stat
from typing import Any

import yaml

from formation_mpc.errors import LimitError, UsageError

#: Largest file a user may hand in (scenario, edge list) [bytes]: 1 MiB.
MAX_FILE_BYTES = 1 << 20
#: Deepest nesting of lists and mappings in a YAML document.
MAX_YAML_DEPTH = 32
#: Most values (scalars, lists, mappings, aliases) in a YAML document.
MAX_YAML_NODES = 100_000
#: Most aliases (``*name``) in a YAML document.
MAX_YAML_ALIASES = 100


def read_user_file(path: str | os.PathLike[str], what: str, max_bytes: int = MAX_FILE_BYTES) -> str:
    """The UTF-8 text of the regular file `path`; UsageError naming `what` (e.g. "scenario file") and the path if
    it is missing, not a regular file, unreadable, larger than max_bytes or not UTF-8."""
    data = read_user_bytes(path, what, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise UsageError(f"cannot read {what} {str(path)!r}: not UTF-8 text (byte {err.start})") from None


def read_user_bytes(path: str | os.PathLike[str], what: str, max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of the regular file `path`; UsageError as `read_user_file` (except for the UTF-8 check).

    Opened non-blocking, so a FIFO put in place between the check and the open does not block either.
    """
    name = str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise UsageError(f"{what} {name!r} not found") from None
    except OSError as err:
        raise UsageError(f"cannot read {what} {name!r}: {err.strerror or err}") from None
    _check_regular(st, what, name, max_bytes)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except OSError as err:
        raise UsageError(f"cannot read {what} {name!r}: {err.strerror or err}") from None
    try:
        _check_regular(os.fstat(fd), what, name, max_bytes)
        chunks, total = [], 0
        while total <= max_bytes:
            chunk = os.read(fd, min(1 << 16, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as err:
        raise UsageError(f"cannot read {what} {name!r}: {err.strerror or err}") from None
    finally:
        os.close(fd)
    if total > max_bytes:
        raise LimitError(f"{what} {name!r} grew past {max_bytes} bytes while being read")
    return b"".join(chunks)


def _check_regular(st: os.stat_result, what: str, name: str, max_bytes: int) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{what} {name!r} is a folder; give a file")
    if not stat.S_ISREG(st.st_mode):
        kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(
            st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file"  # fmt: skip
        raise UsageError(f"{what} {name!r} is {kind}; give a regular file")
    if st.st_size > max_bytes:
        raise LimitError(
            f"{what} {name!r} is {st.st_size} bytes, more than the {max_bytes} bytes allowed "
            f"(formation_mpc.inputs.MAX_FILE_BYTES)"
        )


def check_output_dir(path: str | os.PathLike[str], flag: str = "--out") -> None:
    """UsageError (one line naming `flag`) unless `path` is a folder that exists and is writable, or can be
    created: its nearest existing ancestor is a writable folder. Creates nothing (called before a run starts)."""
    p = os.path.abspath(os.fspath(path))
    name = os.fspath(path)
    if os.path.lexists(p) and not os.path.isdir(p):
        raise UsageError(f"{flag} {name!r} exists and is not a folder; give a folder (it is created if missing)")
    probe = p
    while not os.path.lexists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        raise UsageError(f"{flag} {name!r} cannot be created: {probe!r} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {name!r} cannot be written: no write permission in {probe!r}")


_C = getattr(yaml, "CSafeLoader", None)
_STARTS = (yaml.SequenceStartEvent, yaml.MappingStartEvent)
_ENDS = (yaml.SequenceEndEvent, yaml.MappingEndEvent)


def check_yaml_limits(text: str, source: str) -> None:
    """LimitError "source: ..." if the YAML `text` nests deeper than MAX_YAML_DEPTH or has more than MAX_YAML_NODES
    values or MAX_YAML_ALIASES aliases; syntax errors are left to the loader. Cost: one event scan, stopped at the
    first limit crossed."""
    loader = (_C or yaml.SafeLoader)(text)
    depth = nodes = aliases = 0
    try:
        while loader.check_event():
            event = loader.get_event()
            if isinstance(event, _STARTS):
                depth += 1
                nodes += 1
                if depth > MAX_YAML_DEPTH:
                    raise LimitError(
                        f"{source}:{_line(event)}: nested more than {MAX_YAML_DEPTH} lists/mappings deep; a scenario "
                        "needs 4"
                    )
            elif isinstance(event, _ENDS):
                depth -= 1
            elif isinstance(event, yaml.ScalarEvent):
                nodes += 1
            elif isinstance(event, yaml.AliasEvent):
                nodes += 1
                aliases += 1
                if aliases > MAX_YAML_ALIASES:
                    raise LimitError(f"{source}:{_line(event)}: more than {MAX_YAML_ALIASES} aliases (*name); "
                                     "write the values out")  # fmt: skip
            if nodes > MAX_YAML_NODES:
                raise LimitError(
                    f"{source}:{_line(event)}: more than {MAX_YAML_NODES} values in one document "
                    "(formation_mpc.inputs.MAX_YAML_NODES); a scenario needs a few hundred"
                )
    except yaml.YAMLError as err:
        if "nesting depth" in str(getattr(err, "problem", "")):  # libyaml's own bound (1,000), met while scanning ahead
            raise LimitError(f"{source}:{_line(err)}: nested more than {MAX_YAML_DEPTH} lists/mappings deep; "
                             "a scenario needs 4") from None  # fmt: skip
        return  # reported with its position by the loader that builds the document
    finally:
        loader.dispose()


def _line(event: Any) -> str:
    mark = getattr(event, "start_mark", None) or getattr(event, "problem_mark", None)
    return f"{mark.line + 1}:{mark.column + 1}" if mark is not None else "?"


def safe_loader_class() -> type:
    """The fastest safe loader class available (libyaml's, else PyYAML's own) to derive a project loader from."""
    return _C or yaml.SafeLoader


__all__ = [
    "MAX_FILE_BYTES",
    "MAX_YAML_ALIASES",
    "MAX_YAML_DEPTH",
    "MAX_YAML_NODES",
    "check_output_dir",
    "check_yaml_limits",
    "read_user_bytes",
    "read_user_file",
    "safe_loader_class",
]
