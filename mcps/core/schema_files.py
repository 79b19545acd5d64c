"""schemas/*.json: the message schemas as data files, generated from the typed messages."""
from __future__ import annotations

import json
from pathlib import Path

from mcps.core.messages import MESSAGE_TYPES, json_schema


def render(t) -> str:
    return json.dumps(json_schema(t), indent=2, sort_keys=True) + "\n"


def write_files(out: str | Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for t in MESSAGE_TYPES:
        p = out / f"{t.__name__}.json"
        p.write_text(render(t))
        paths.append(p)
    return paths


def check_files(out: str | Path) -> list[str]:
    """Names of schema files that are missing or differ from the code."""
    out = Path(out)
    return [t.__name__ for t in MESSAGE_TYPES
            if not (out / f"{t.__name__}.json").exists() or (out / f"{t.__name__}.json").read_text() != render(t)]
