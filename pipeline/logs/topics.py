"""The one topic picker: per role, the first configured topic present in the log, type-checked.

``candidates`` come from a dataset's registry entry (``topics:``); the role ``video`` is an alias
of ``image`` (a dataset may list both: video topics are tried first). A required role with no
present topic is ``missing_topic``; a present topic of a type the role does not accept
(:data:`fleetdata.pipeline.logs.messages.ROLE_TYPES`) is ``wrong_schema``. Both name the log and list what
the log has.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from fleetdata.pipeline.logs.errors import LogError
from fleetdata.pipeline.logs.messages import ROLE_TYPES


def role_candidates(topics: Mapping[str, Iterable[str]], role: str) -> tuple[str, ...]:
    """Configured topic names for ``role`` in preference order (``image`` takes ``video`` first)."""
    if role == "image":
        return tuple(topics.get("video", ())) + tuple(topics.get("image", ()))
    return tuple(topics.get(role, ()))


def missing_detail(source: str, role: str, candidates: Iterable[str], available: Mapping[str, str]) -> str:
    return f"{source}: none of the {role} topics {list(candidates)} is in the log (topics present: {sorted(available)})"


def pick_topics(
    available: Mapping[str, str],
    topics: Mapping[str, Iterable[str]],
    roles: Iterable[str],
    required: Iterable[str],
    source: str,
) -> dict[str, str]:
    """role -> topic for each of ``roles`` that the log has; raises LogError (see module docstring)."""
    chosen: dict[str, str] = {}
    for role in roles:
        candidates = role_candidates(topics, role)
        present = [t for t in candidates if t in available]
        if not present:
            continue
        topic = present[0]
        if available[topic] not in ROLE_TYPES[role]:
            raise LogError(
                "wrong_schema",
                f"{source}: topic {topic} has type {available[topic]}, expected one of {sorted(ROLE_TYPES[role])}",
            )
        chosen[role] = topic
    for role in required:
        if role not in chosen:
            raise LogError("missing_topic", missing_detail(source, role, role_candidates(topics, role), available))
    return chosen
