"""A build's closing summary: what it lost, and which datasets came out empty or without training data.

:func:`summarize` is a pure function of the build's merged tables (``episodes.parquet``: its
``dataset`` and ``split`` columns; ``quarantine.parquet``: ``reason`` and ``source``) and the
datasets the build took; :func:`summary_lines` and :func:`empty_datasets_error` word it. The CLI
exits non-zero when a dataset yielded no episode (:attr:`BuildSummary.empty`): every one of its
logs was quarantined, e.g. by a mistyped topic (``missing_topic``). A dataset with episodes but
none in train (:attr:`BuildSummary.no_train`) gets one warning line: it adds no anchors, no fitted
scale and no train shards.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import pyarrow as pa

from fleetdata.schemas.tables import FITTED_SPLITS, SPLITS

TOP_FILES = 3  # files named per quarantine reason


@dataclass(frozen=True)
class ReasonCount:
    reason: str
    rows: int
    files: int
    top: tuple[tuple[str, int], ...]  # (source, rows) of the files with the most rows


@dataclass(frozen=True)
class BuildSummary:
    reasons: tuple[ReasonCount, ...] = ()  # most rows first
    empty: tuple[str, ...] = ()  # datasets with no episode
    no_train: dict[str, dict[str, int]] = field(default_factory=dict)  # dataset -> episodes per split

    @property
    def quarantined(self) -> int:
        return sum(r.rows for r in self.reasons)


def summarize(episodes: pa.Table | None, quarantine: pa.Table | None, datasets: Sequence[str]) -> BuildSummary:
    """The summary of a build that took ``datasets``; a table the build did not write is None
    (then nothing is said about it). Ties order by name, so the same tables give the same lines."""
    reasons: list[ReasonCount] = []
    if quarantine is not None and quarantine.num_rows:
        per: dict[str, Counter] = {}
        for reason, source in zip(quarantine.column("reason").to_pylist(), quarantine.column("source").to_pylist()):
            per.setdefault(reason, Counter())[source] += 1
        for reason, files in per.items():
            top = sorted(files.items(), key=lambda kv: (-kv[1], kv[0]))[:TOP_FILES]
            reasons.append(ReasonCount(reason, sum(files.values()), len(files), tuple(top)))
        reasons.sort(key=lambda r: (-r.rows, r.reason))
    if episodes is None:
        return BuildSummary(tuple(reasons))
    splits: dict[str, Counter] = {d: Counter() for d in datasets}
    for dataset, split in zip(episodes.column("dataset").to_pylist(), episodes.column("split").to_pylist()):
        splits.setdefault(dataset, Counter())[split] += 1
    empty = tuple(sorted(d for d, c in splits.items() if not c))
    no_train = {
        d: {s: c[s] for s in SPLITS if c[s]}
        for d, c in sorted(splits.items())
        if c and not any(c[s] for s in FITTED_SPLITS)
    }
    return BuildSummary(tuple(reasons), empty, no_train)


def summary_lines(summary: BuildSummary, quarantine_location: str) -> list[str]:
    """The closing summary's lines: quarantine rows per reason with their top files, then one
    ``warning:`` line per dataset without train episodes."""
    lines = []
    if summary.reasons:
        lines.append(f"quarantine: {summary.quarantined} row(s) in {quarantine_location}")
        width = max(len(r.reason) for r in summary.reasons)
        for r in summary.reasons:
            top = ", ".join(f"{source} ({n})" for source, n in r.top)
            more = f", +{r.files - len(r.top)} more" if r.files > len(r.top) else ""
            lines.append(f"  {r.reason:<{width}s} {r.rows:6d} row(s) in {r.files} file(s): {top}{more}")
    for dataset, counts in summary.no_train.items():
        held = ", ".join(f"{s} {n}" for s, n in counts.items())
        lines.append(
            f"warning: dataset {dataset!r} has no train episode ({held}): it adds no anchors, no fitted scale and "
            "no train shards; give its sources `split: train` or change params.split"
        )
    return lines


def empty_datasets_error(summary: BuildSummary) -> str | None:
    """The one-line error for datasets that yielded no episode (the build's exit status is then 1)."""
    if not summary.empty:
        return None
    names = ", ".join(repr(d) for d in summary.empty)
    return f"dataset(s) {names} yielded no episode: every log was quarantined (reasons above)"
