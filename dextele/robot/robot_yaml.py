"""Reading ``robot.yaml``: bounded in size, strict UTF-8, the C YAML parser, no duplicate keys.

A descriptor is small (the built-in ones are under 10 KiB), so a file above :data:`ROBOT_YAML_MAX_BYTES`
is refused before it is parsed. Parsing uses libyaml (``yaml.CSafeLoader``) where PyYAML was built with it,
else the pure-Python safe loader. A key given twice in one mapping is an error naming the key and both
lines, where plain YAML loaders silently keep the last value.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from dextele.errors import DescriptorError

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
        DescriptorError: missing, larger than :data:`ROBOT_YAML_MAX_BYTES`, not UTF-8, not YAML, nested
            too deeply, or a key given twice; one line naming the file.
    """
    try:
        size = path.stat().st_size
        if size > ROBOT_YAML_MAX_BYTES:
            raise DescriptorError(f"{path}: file size: {size} bytes; expected at most {ROBOT_YAML_MAX_BYTES} "
                                  f"bytes (1 MiB) for a robot.yaml")
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DescriptorError(f"{path}: no such file; expected a robot.yaml or a folder holding one") from None
    except IsADirectoryError:
        raise DescriptorError(f"{path}: is a directory; expected a robot.yaml file") from None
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
        raise DescriptorError(f"{path}: not valid YAML: {str(exc).splitlines()[0]}") from None
    except RecursionError:
        raise DescriptorError(f"{path}: not valid YAML: nested too deeply; expected a flat descriptor") from None
