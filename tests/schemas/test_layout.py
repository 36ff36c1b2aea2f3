"""schemas/layout.py: the build's paths come from its templates, and every artefact a build
writes lies at one of them."""

from __future__ import annotations

import json
from fnmatch import fnmatchcase

from fleetdata.schemas import layout


def test_templates_format_and_glob():
    assert layout.TIMELINE.format(episode_id="ab12") == "timeline/ab12.parquet"
    assert layout.LABELS_QUARANTINE.format(source="s1") == "labels/s1/quarantine.parquet"
    assert layout.SHARDS.format(fmt="wds", split="val") == "wds/val"
    assert layout.pattern(layout.LABEL_STATS) == "labels/*.stats.json"
    assert layout.pattern(layout.TASK_MARKER) == ".tasks/*/*.json"
    # a source's folder name is a fixed hash: changing it would move every build's parts
    assert layout.source_slug("fleet", "a/b") == "8fff57fa48cf7526"


def test_every_artefact_of_a_build_lies_at_a_layout_path(tiny_build):
    out = tiny_build(workers=1).out
    files = [
        layout.EPISODES,
        layout.QUARANTINE,
        layout.TIMELINE,
        layout.INGEST_EPISODES,
        layout.INGEST_QUARANTINE,
        layout.FRAMES,
        layout.VIDEO_QUARANTINE,
        layout.VIDEO_VIEWS,
        layout.LABELS,
        layout.LABEL_STATS,
        layout.LABELS_QUARANTINE,
        layout.NORMALIZATION,
        layout.SAMPLES,
        layout.SHARD_GROUP_QUARANTINE,
        layout.SHARD_GROUP_INDEX,
        layout.REPORT_PART,
    ]
    folders = [layout.ANCHORS_DIR, layout.SHARDS, layout.PREFERENCES_DIR, layout.REPORT_DIR]
    patterns = [layout.pattern(t) for t in files] + [layout.pattern(f) + "/*" for f in folders]
    manifest = json.loads((out / layout.MANIFEST).read_text())
    stray = [a["path"] for a in manifest["artefacts"] if not any(fnmatchcase(a["path"], p) for p in patterns)]
    assert not stray
    assert {layout.EPISODES, layout.QUARANTINE, layout.NORMALIZATION, layout.ANCHOR_ASSIGNMENT} <= {
        a["path"] for a in manifest["artefacts"]
    }
