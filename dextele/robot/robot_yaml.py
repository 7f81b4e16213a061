"""Reading ``robot.yaml``: bounded in size, strict UTF-8, the C YAML parser, no duplicate keys.

A descriptor is small (the built-in ones are under 10 KiB), so a file above :data:`ROBOT_YAML_MAX_BYTES`
is refused before it is parsed. Parsing uses libyaml (``yaml.CSafeLoader``) where PyYAML was built with it,
else the pure-Python safe loader. A key given twice in one mapping is an error naming the key and both
lines, where plain YAML loaders silently keep the last value.
"""

from __future__ import annotations

import stat
from pathlib import Path
from typing import Any

import yaml

from dextele.errors import DescriptorError, first_line

#: [bytes] largest robot.yaml read (1 MiB); larger files are refused unread
ROBOT_YAML_MAX_BYTES = 1 << 20

_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class DuplicateKeyError(yaml.YAMLError):
    """A mapping gives the same key twice.

    Attributes:
        key: The repeated key.
        first_line: 1-based line of its first occurrence.
        line: 1-based line of the repetition.
    """

    def __init__(self, key: Any, first_line: int, line: int):
        super().__init__(f"duplicate key {key!r}")
        self.key, self.first_line, self.line = key, first_line, line


class UniqueKeyLoader(_BaseLoader):
    """A safe YAML loader that refuses a key repeated within one mapping (merge keys ``<<`` excepted)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                seen = key in first_line
            except TypeError:  # an unhashable key; the base constructor reports it
                continue
            if seen:
                raise DuplicateKeyError(key, first_line[key], key_node.start_mark.line + 1)
            first_line[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


def read_robot_yaml(path: Path) -> Any:
    """Parse a ``robot.yaml``.

    Args:
        path: The file.

    Returns:
        The parsed document (a mapping for any sensible descriptor; the caller checks its shape).

    Raises:
        DescriptorError: missing, not a regular file, larger than :data:`ROBOT_YAML_MAX_BYTES`, not UTF-8,
            not YAML, nested too deeply, or a key given twice; one line naming the file.
    """
    try:
        raw = read_bounded(path, ROBOT_YAML_MAX_BYTES, "1 MiB", "robot.yaml")
    except FileNotFoundError:
        raise DescriptorError(f"{path}: no such file; expected a robot.yaml or a folder holding one") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise DescriptorError(f"{path}: line {line}: byte {raw[exc.start]:#04x} is not valid UTF-8; "
                              f"expected a UTF-8 text file") from None
    try:
        return yaml.load(text, Loader=UniqueKeyLoader)
    except DuplicateKeyError as exc:
        raise DescriptorError(f"{path}: line {exc.line}: {exc.key}: key given twice (first at line "
                              f"{exc.first_line}); expected each key once per mapping") from None
    except yaml.MarkedYAMLError as exc:
        where = exc.problem_mark or exc.context_mark
        line = f"line {where.line + 1}: " if where is not None else ""
        problem = exc.problem or exc.context or "invalid YAML"
        raise DescriptorError(f"{path}: {line}not valid YAML: {problem.splitlines()[0]}") from None
    except yaml.YAMLError as exc:
        raise DescriptorError(f"{path}: not valid YAML: {first_line(exc)}") from None
    except RecursionError:
        raise DescriptorError(f"{path}: not valid YAML: nested too deeply; expected a flat descriptor") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise DescriptorError(f"{path}: not valid YAML: {first_line(exc)}") from None


def read_bounded(path: Path, max_bytes: int, shown: str, what: str) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``, read without ever holding more than that.

    Args:
        path: The file.
        max_bytes: Largest size accepted [bytes].
        shown: ``max_bytes`` for people (``"1 MiB"``).
        what: What the file is, for the message (``"robot.yaml"``).

    Raises:
        FileNotFoundError: no such file.
        DescriptorError: not a regular file (a folder, a device, a pipe), or larger than ``max_bytes``.
    """
    if not stat.S_ISREG(path.stat().st_mode):
        raise DescriptorError(f"{path}: not a regular file; expected a {what} file")
    with path.open("rb") as f:
        raw = f.read(max_bytes + 1)
    if len(raw) > max_bytes:
        raise DescriptorError(f"{path}: file size: {path.stat().st_size} bytes; expected at most {max_bytes} "
                              f"bytes ({shown}) for a {what}")
    return raw


def peek_robot_name(folder: Path) -> str:
    """The ``name`` field of ``folder/robot.yaml`` without full validation (for plugin listing)."""
    path = Path(folder) / "robot.yaml"
    data = read_robot_yaml(path)
    if not isinstance(data, dict) or not isinstance(data.get("name"), str):
        raise DescriptorError(f"{path}: name: missing; expected the robot's name as a string")
    return data["name"]
