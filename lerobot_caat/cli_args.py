"""Settings as LeRobot's command line reads them (``--policy.dim_model=32``), for the commands this package
runs (the benchmark harness) and for callers that build ``lerobot-train`` commands from a dict."""

from __future__ import annotations

import json
from collections.abc import Mapping


def cli_value(value: object) -> str:
    """A value as draccus reads it on the command line: strings as they are, JSON for the rest (booleans,
    None and sequences, e.g. ``true``, ``null``, ``[16,16]``)."""
    return value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))


def cli_flags(prefix: str, settings: Mapping[str, object]) -> list[str]:
    """``--<prefix>.<field>=<value>`` for every setting, e.g. ``cli_flags("policy", {"n_heads": 2})``."""
    return [f"--{prefix}.{key}={cli_value(value)}" for key, value in settings.items()]
