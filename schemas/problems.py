"""Problems found in the input, and the quarantine rows they become.

A :class:`Problem` is one rejected file or span: a reason code from
``schemas.tables.QUARANTINE_REASONS``, a detail naming the file and what is wrong, and the time
range (ns, source header-stamp clock) when known. :func:`quarantine_rows` turns a source's
problems, each with its episode id or None, into QUARANTINE rows of one stage, and
:func:`quarantine_table` rows into a table that passes the schema.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import pyarrow as pa

from fleetdata.schemas.validate import conform, schema_for


@dataclass(frozen=True)
class Problem:
    """Something wrong with a source: becomes a quarantine row."""

    reason: str
    detail: str
    t_start_ns: int | None = None
    t_end_ns: int | None = None


def printable(text: str) -> str:
    """``text`` as valid UTF-8: bytes of a non-UTF-8 file name (which Python holds as lone
    surrogates) become backslash escapes, so the row still names the file."""
    return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def quarantine_rows(source: str, stage: str, problems: Iterable[tuple[str | None, Problem]]) -> list[dict[str, Any]]:
    """QUARANTINE rows (dicts) of ``(episode id or None, problem)`` pairs of one source and stage."""
    return [
        {
            "source": printable(source),
            "stage": stage,
            "reason": p.reason,
            "detail": printable(p.detail),
            "episode_id": ep,
            "t_start_ns": p.t_start_ns,
            "t_end_ns": p.t_end_ns,
        }
        for ep, p in problems
    ]


def quarantine_table(rows: list[dict[str, Any]]) -> pa.Table:
    """QUARANTINE rows as a table, checked against the schema."""
    return conform(pa.Table.from_pylist(rows, schema=schema_for("quarantine")), "quarantine")
