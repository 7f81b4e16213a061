"""The batch manifest: JSON Lines, one row per (input clip, robot, method), in input order.

A row holds ``input``, ``rel`` (its path under the folder searched), ``clip``, ``robot``, ``method``,
``output``, ``key`` (the content hash the output was made from), ``version``, ``status`` (``ok`` or
``error``), ``error`` (one line, or null), ``error_kind`` (``input`` for a bad file), ``frames``,
``chunks``, ``wall_s`` (worker seconds spent on it) and ``metrics``: the paper's metrics of the commands
(``mpjpe``, ``quat``, ``ve``, ``ae``, ``finger``) and the motion-limiter columns (``safety``), as
``dextele retarget`` embeds them in a trajectory. Non-finite numbers are written as null.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from dextele.errors import InputError
from dextele.io import atomic_write_text, loads_json

REQUIRED = ("input", "robot", "method", "status")


class ManifestError(InputError):
    """A manifest file does not meet its format."""


def write_manifest(path: os.PathLike | str, rows: list[dict]) -> None:
    """Write the rows atomically, one JSON object a line."""
    atomic_write_text(path, "".join(json.dumps(r, allow_nan=False, sort_keys=True) + "\n" for r in rows))


def read_manifest(path: os.PathLike | str) -> list[dict]:
    """The rows of a manifest.

    Raises:
        ManifestError: one line naming the file, the line and what is wrong.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ManifestError(f"{path}: no such file; expected a manifest written by 'dextele batch'") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f"{path}: cannot read ({exc}); expected a JSON Lines manifest") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        row = loads_json(line, ManifestError, f"{path}: line {n}")
        if not isinstance(row, dict):
            raise ManifestError(f"{path}: line {n}: a {type(row).__name__}; expected a JSON object per line")
        missing = [k for k in REQUIRED if k not in row]
        if missing:
            raise ManifestError(f"{path}: line {n}: {missing[0]}: missing; expected keys {', '.join(REQUIRED)}")
        if row["status"] == "ok" and not isinstance(row.get("metrics"), dict):
            raise ManifestError(f"{path}: line {n}: metrics: {row.get('metrics')!r}; expected an object for a "
                                f"row with status ok")
        rows.append(row)
    if not rows:
        raise ManifestError(f"{path}: no rows; expected a manifest written by 'dextele batch'")
    return rows


def summarise(rows: list[dict]) -> dict:
    """``{robot: {method: table row}}``: the metrics of the ``ok`` rows, each clip weighed by what it measured
    (:func:`dextele.retarget.runner.aggregate_rows`), ``clips``, ``failed``, ``frames``, ``wall_s`` and
    ``frames_per_s`` (frames over the summed worker seconds)."""
    from dextele.retarget.runner import aggregate_rows, column_weights, flat_metrics

    groups: dict[str, dict[str, list[dict]]] = {}
    for row in rows:
        groups.setdefault(row["robot"], {}).setdefault(row["method"], []).append(row)
    out = {}
    for robot, methods in groups.items():
        for method, group in methods.items():
            ok = [r for r in group if r["status"] == "ok"]
            items = [(flat_metrics(r["metrics"]), r["metrics"]["safety"],
                      column_weights(r["metrics"], int(r["frames"]))) for r in ok]
            limited = all(r["metrics"]["safety"].get("limited", True) for r in ok)
            table_row = aggregate_rows(items, limited) if items else {}
            frames = sum(int(r["frames"]) for r in ok)
            wall = sum(float(r.get("wall_s") or 0.0) for r in ok)
            table_row |= {"clips": len(ok), "failed": len(group) - len(ok), "frames": frames, "wall_s": wall,
                          "frames_per_s": frames / wall if wall > 0 else float("nan"), "mode": "offline"}
            out.setdefault(robot, {})[method] = table_row
    return out
