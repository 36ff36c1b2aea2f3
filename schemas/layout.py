"""The build folder's layout: every artefact's path relative to the build root, once.

Templates are ``str.format`` strings (``TIMELINE.format(episode_id=...)``); :func:`pattern`
turns one into a glob. ``{source}`` is a source's folder name, :func:`source_slug`; ``{group}`` a shard group's
five-digit number, :func:`shard_group`; ``{split}``
one of train/val/eval/test (:data:`fleetdata.schemas.tables.SPLITS`); ``{name}`` a shard file name
(:func:`fleetdata.schemas.shard_format.shard_name`)::

    manifest.json                          every artefact: path, sha256, rows, kind, stage, task key
    episodes.parquet                       one row per episode, every source (schemas: episodes)
    quarantine.parquet                     every stage's rejections, with reasons
    timeline/{episode_id}.parquet          20 Hz ticks of one episode (schemas: timeline)
    ingest/{source}/episodes.parquet       one source's episodes, merged into episodes.parquet
    ingest/{source}/quarantine.parquet     one source's ingest rejections
    frames/{episode_id}.parquet            undistorted 352x128 JPEG per tick (schemas: frames)
    video/{source}/quarantine.parquet      one source's undecodable spans
    video/{source}/views.json              each episode's view geometry (schemas.view: K, lens centre)
    labels/{episode_id}.parquet            raw labels (samples without the normalised fields)
    labels/{episode_id}.stats.json         the episode's mergeable stats partial
    labels/{source}/quarantine.parquet     one source's label problems (gps_unusable)
    stats/normalization.json               per-dataset scales and statistics
    samples/{episode_id}.parquet           training samples (schemas: samples)
    anchors/                               anchors.npy, anchors_m.npz, anchors.json, assignment.npz
                                           (anchors.io), assignment.parquet (anchor id per sample)
                                           and usage.parquet (samples per dataset, split and anchor)
    parquet/{split}/part-GGGGG-NNNNNN.parquet  shards of frame chunks, group GGGGG's NNNNNN-th
    wds/{split}/shard-GGGGG-NNNNNN.tar         (nothing else in the folder)
    shards/{fmt}/{split}.index.json        each shard folder's chunk index (shard_format): the
                                           groups' indexes, concatenated in group order
    shards/groups/{group}/{fmt}/{split}.json  one shard group's index of its shards of a split
    shards/groups/{group}/quarantine.parquet  targets of that group left out of the shards
    preferences/                           per fleet log; its sub-layout is pipeline.preferences.stage's
    report_parts/{source}.arrow            one source's report partial (pipeline.report.partials)
    report/                                index.html and its plots
    .tasks/{stage}/{key}.json              task completion markers (not artefacts)
    .cache/sources.json                    the sources' stat cache (dags.fingerprints; not an artefact)

``fleetdata ingest`` writes the first four of these (timelines and the two merged tables).
"""

from __future__ import annotations

import hashlib
import re

MANIFEST = "manifest.json"
EPISODES = "episodes.parquet"
QUARANTINE = "quarantine.parquet"
TIMELINE = "timeline/{episode_id}.parquet"
INGEST_EPISODES = "ingest/{source}/episodes.parquet"
INGEST_QUARANTINE = "ingest/{source}/quarantine.parquet"
FRAMES_DIR = "frames"
FRAMES = FRAMES_DIR + "/{episode_id}.parquet"
VIDEO_QUARANTINE = "video/{source}/quarantine.parquet"
VIDEO_VIEWS = "video/{source}/views.json"
LABELS = "labels/{episode_id}.parquet"
LABEL_STATS = "labels/{episode_id}.stats.json"
LABELS_QUARANTINE = "labels/{source}/quarantine.parquet"
NORMALIZATION = "stats/normalization.json"
SAMPLES = "samples/{episode_id}.parquet"
ANCHORS_DIR = "anchors"
ANCHORS = ANCHORS_DIR + "/anchors.npy"
ANCHORS_META = ANCHORS_DIR + "/anchors.json"
ANCHOR_ASSIGNMENT = ANCHORS_DIR + "/assignment.parquet"
ANCHOR_USAGE = ANCHORS_DIR + "/usage.parquet"
SHARDS = "{fmt}/{split}"  # fmt: one of schemas.shard_format.FORMATS
# Outside the shard folder: polars and Hugging Face datasets read every file of a folder they are given.
SHARD_INDEX = "shards/{fmt}/{split}.index.json"
SHARD_GROUP_INDEX = "shards/groups/{group}/{fmt}/{split}.json"
SHARD_GROUP_QUARANTINE = "shards/groups/{group}/quarantine.parquet"
PREFERENCES_DIR = "preferences"
REPORT_DIR = "report"
REPORT_PART = "report_parts/{source}.arrow"
SOURCE_STAT_CACHE = ".cache/sources.json"
TASKS_DIR = ".tasks"
TASK_MARKER = TASKS_DIR + "/{stage}/{key}.json"


def source_slug(dataset: str, source: str) -> str:
    """A source's folder name: a hash of its dataset and identity (identities hold slashes)."""
    return hashlib.sha256(f"{dataset}\0{source}".encode()).hexdigest()[:16]


def shard_group(dataset: str, source: str, groups: int) -> int:
    """The shard group of a source, 0 <= group < ``groups``: a bucket of its slug's hash, so a
    source's group never depends on which other sources a build holds."""
    return int(source_slug(dataset, source), 16) % groups


def group_name(group: int) -> str:
    """A shard group's ``{group}`` in paths and shard names: five digits."""
    return f"{group:05d}"


def pattern(template: str) -> str:
    """The glob matching every path of ``template`` (each ``{field}`` becomes ``*``)."""
    return re.sub(r"\{[a-z_]+\}", "*", template)
