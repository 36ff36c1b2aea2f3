"""The ``fleetdata`` command line. Each subcommand is a thin shell over a library function.

Errors in arguments or inputs print one line ``fleetdata: error: ...`` and exit with status 2
(usage) or 1 (runtime).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TypeVar

from fleetdata import package_version
from fleetdata.pipeline.sample_data.releases import SAMPLE_RELEASES


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump), so scripts and humans see the reason."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (try --help)\n")


class CliError(Exception):
    """A runtime problem to report as one line and exit status 1."""


class UsageError(CliError):
    """An argument found wrong only once its context is known (e.g. a stage the product lacks):
    one line and exit status 2, like argparse's own errors."""


def _writable_dir(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise CliError(f"cannot write to {path}: {exc.strerror or exc}") from exc
    return path


_Number = TypeVar("_Number", int, float)


def _parse(text: str, kind: type[_Number]) -> _Number:
    """``text`` as an int or float, or the argparse error saying what it is not."""
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {'an integer' if kind is int else 'a number'}: {text!r}") from None


def _positive_float(text: str) -> float:
    value = _parse(text, float)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _sizes(text: str) -> tuple[float, ...]:
    """``--sizes A,B``: two or more distinct positive minutes."""
    from fleetdata.bench.e2e import parse_sizes

    try:
        return parse_sizes(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _count(text: str) -> int:
    """A positive whole count, also in float notation (``2e7``)."""
    value = _parse(text, float)
    if value < 1 or value != int(value):
        raise argparse.ArgumentTypeError(f"must be a whole number of at least 1, got {text}")
    return int(value)


def _positive_int(text: str) -> int:
    value = _parse(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return value


def _even_size(text: str) -> int:
    value = _parse(text, int)
    if value < 32 or value % 2:
        raise argparse.ArgumentTypeError(f"must be an even number of pixels >= 32 (H.264 4:2:0), got {text}")
    return value


def cmd_sample_data(args: argparse.Namespace) -> int:
    from fleetdata.pipeline.sample_data.generate import OutputFolderError, SampleDataConfig, generate

    out = _writable_dir(Path(args.out))
    cfg = SampleDataConfig(
        out=out,
        seed=args.seed,
        minutes=args.minutes,
        width=args.width,
        height=args.height,
        workers=args.workers,
        datasets=tuple(args.only) if args.only else None,
        h264_bframes=args.h264_bframes,
        force=args.force,
    )
    try:
        manifest = generate(cfg, progress=not args.quiet)
    except OutputFolderError as exc:
        raise CliError(str(exc)) from exc
    by_kind: dict[str, list[dict]] = {}
    for log in manifest["logs"]:
        by_kind.setdefault(log["dataset"], []).append(log)
    for dataset, logs in sorted(by_kind.items()):
        seconds = sum(log["duration_s"] for log in logs)
        print(f"{dataset:14s} {len(logs):3d} log(s) {seconds / 60:6.2f} min  e.g. {out / logs[0]['path']}")
    print(f"ground truth in {out / 'truth'}, calibration in {out / 'calibration'}, manifest {out / 'manifest.json'}")
    return 0


def cmd_ingest(args: argparse.Namespace) -> int:
    _spec_yaml(args.spec)
    from fleetdata.dags.spec import SpecError, load_spec, resolve_sources
    from fleetdata.pipeline.ingest.run import format_summary, ingest_sources
    from fleetdata.pipeline.ingest.stage import SplitConfig
    from fleetdata.schemas import layout

    try:
        spec = load_spec(Path(args.spec), args.root)
    except SpecError as exc:
        raise CliError(str(exc)) from exc
    assert spec.registry is not None  # load_spec always builds one
    datasets, embodiments = spec.registry.datasets, spec.registry.embodiments
    refs = resolve_sources(spec)
    if not refs:
        raise CliError(f"{args.spec}: the spec's globs match no logs (run `make sample-data` first?)")
    out = _writable_dir(Path(args.out))
    summaries = ingest_sources(
        refs, datasets, embodiments, out, split_cfg=SplitConfig(**spec.params.get("split", {})), progress=not args.quiet
    )
    print(format_summary(summaries))
    quarantined = sum(s["quarantined"] for s in summaries)
    if quarantined:
        print(f"{quarantined} quarantine row(s): {out / layout.QUARANTINE}")
    return 1 if args.strict and quarantined else 0


def _local_root(text: str) -> Path:
    """A build root given as a path or a ``file://`` URL; the report needs a local build."""
    import fsspec.core
    from fsspec.implementations.local import LocalFileSystem

    fs, path = fsspec.core.url_to_fs(text)
    if not isinstance(fs, LocalFileSystem):
        raise CliError(
            f"{text}: this command needs a local build folder; copy the build from {fs.protocol!r} "
            "first (`fleetdata validate` checks the copy)"
        )
    return Path(path)


def _build_location(text: str) -> str | Path:
    """A build given as a local folder (made, checked writable) or an object-store URL."""
    from fleetdata.storage.store import is_remote

    return text if is_remote(text) else _writable_dir(_local_root(text))


def _spec_yaml(path: str) -> None:
    """The spec's YAML read with the bounded loader before the pipeline is imported (seconds):
    an alias bomb or a binary file is refused at once."""
    from fleetdata.schemas.bounded_yaml import YamlError, read_yaml

    try:
        read_yaml(Path(path), "build spec")
    except YamlError as exc:
        raise CliError(str(exc)) from exc


def cmd_build(args: argparse.Namespace) -> int:
    _spec_yaml(args.spec)
    from fleetdata.dags.lock import BuildLocked
    from fleetdata.dags.runner import (
        BuildArgumentError,
        BuildStorageError,
        SchedulerUnreachable,
        format_report,
        run_build,
    )
    from fleetdata.dags.spec import SpecError, check_output, load_spec

    try:  # before the build folder is made: it may be the spec's error to make it there
        check_output(load_spec(Path(args.spec), args.root), args.out)
    except SpecError as exc:
        raise CliError(str(exc)) from exc
    out = _build_location(args.out)
    try:
        report = run_build(
            Path(args.spec),
            out,
            scheduler=args.scheduler,
            workers=args.workers,
            product=args.product,
            progress=not args.quiet,
            until=args.until,
            rehash=args.rehash,
            root=args.root,
        )
    except BuildArgumentError as exc:
        raise UsageError(str(exc)) from exc
    except (SpecError, BuildLocked, SchedulerUnreachable, BuildStorageError, PermissionError) as exc:
        raise CliError(str(exc)) from exc
    if report.dashboard:
        print(f"dask dashboard: {report.dashboard}")
    from fleetdata.pipeline.ingest.run import format_summary

    merged = [r for r in report.results if r.stage == "episodes" and r.ok]
    if merged:
        print(format_summary(merged[0].payload["summaries"]))
    print(format_report(report))
    cached, skipped = report.timings.get("sources", {}).get("cached", 0), sum(r.skipped for r in report.results)
    if not args.rehash and (cached or skipped):
        # Signatures, not bytes: a file rewritten with its size and mtime kept goes unseen here.
        print(
            f"trusted {cached} source(s) and {skipped} done task(s) by unchanged size and mtime (ETag on a store); "
            "--rehash re-reads their bytes"
        )
    print(f"manifest: {report.manifest_path}")
    from fleetdata.dags.summary import empty_datasets_error, summary_lines

    for line in summary_lines(report.summary, f"{report.manifest_path.rsplit('/', 1)[0]}/quarantine.parquet"):
        print(line)
    if report.failed:
        return 1
    empty = empty_datasets_error(report.summary)
    if empty:  # the build is complete, but a dataset the spec asked for gave nothing
        raise CliError(empty)
    return 1 if args.strict and report.summary.quarantined else 0


def cmd_report(args: argparse.Namespace) -> int:
    from fleetdata.dags.manifest import record_report
    from fleetdata.pipeline.report.stage import build_report

    root = _local_root(args.build)
    if not root.is_dir():
        raise CliError(f"{args.build}: no such build folder")
    summary = build_report(root)
    if (root / "manifest.json").is_file():
        record_report(root, summary)  # so `fleetdata validate` still passes
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(f"report: {root / 'report' / 'index.html'}")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from fleetdata.dags.manifest import validate_build

    problems = validate_build(args.build)
    for p in problems:
        print(p)
    if problems:
        raise CliError(f"{args.build}: {len(problems)} problem(s)")
    print(f"{args.build}: every artefact matches the manifest and its schema")
    return 0


def _build_dir(text: str) -> Path:
    """A local build folder (one with a manifest), or a CliError naming what is missing."""
    root = _local_root(text)
    if not (root / "manifest.json").is_file():
        raise CliError(f"{text}: not a build folder (no manifest.json; run `fleetdata build` first)")
    return root


def _computed(compute, *args, **kwargs):
    """``compute(*args, **kwargs)``, its bad-input errors (ValueError, OSError) as one-line CliErrors."""
    try:
        return compute(*args, **kwargs)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from exc


def cmd_eval(args: argparse.Namespace) -> int:
    from fleetdata.evaluation.run import evaluate_build, render_table

    predictions = Path(args.predictions) if args.predictions else None
    report = _computed(evaluate_build, _build_dir(args.build), args.predictor, predictions, args.split)
    print(json.dumps(report, sort_keys=True) if args.json else render_table(report))
    return 0


def cmd_interventions(args: argparse.Namespace) -> int:
    from fleetdata.pipeline.report.deployment import deployment_metrics, deployment_table
    from fleetdata.pipeline.report.stage import min_takeover_s

    root = _build_dir(args.build)
    manifest = json.loads((root / "manifest.json").read_text())
    metrics = _computed(deployment_metrics, root, min_takeover_s(manifest))
    print(json.dumps(metrics, sort_keys=True) if args.json else deployment_table(metrics))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from fleetdata.pipeline.export.lerobot import export_lerobot

    root = _build_dir(args.build)
    summary = _computed(
        export_lerobot,
        root,
        Path(args.out),
        args.split,
        progress=not args.quiet,
        overwrite=args.overwrite,
        workers=args.workers,
    )
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(f"{args.out}: LeRobot v3.0 dataset, {summary['episodes']} episodes, {summary['frames']} frames")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from fleetdata.pipeline.report.gallery import draw_sample

    _computed(draw_sample, _build_dir(args.build), args.sample_key, Path(args.out))
    print(f"{args.out}: sample {args.sample_key}")
    return 0


def cmd_check_table(args: argparse.Namespace) -> int:
    from fleetdata.schemas.validate import SchemaError, validate_parquet

    try:
        rows = validate_parquet(args.file, args.table)
    except SchemaError as exc:
        raise CliError(str(exc)) from exc
    print(f"{args.file}: valid {args.table} table, {rows} rows")
    return 0


# The benchmarks each option of ``fleetdata bench`` is for (those without a default): given to a run
# of none of them it would be silently ignored, so it is a usage error instead. ``--build`` is the
# loader's only: the video benchmark times the remap of a 1920x1080 fisheye clip it generates, and a
# build holds only the already remapped 352x128 frames.
BENCH_OPTIONS = {
    "build": ("loader",),
    "n": ("anchors",),
    "cluster": ("anchors",),
    "segments": ("scale",),
    "sizes": ("e2e",),
    "measured": ("plan",),
    "groups": ("plan",),
}


def _check_bench_options(args: argparse.Namespace, names: list[str]) -> None:
    for option, benches in BENCH_OPTIONS.items():
        if getattr(args, option) not in (None, False) and not set(benches) & set(names):
            raise UsageError(f"--{option} is for `bench {' / '.join(benches)}` only, not `bench {args.name}`")


def cmd_bench(args: argparse.Namespace) -> int:
    results = {}
    names = BENCHES if args.name == "all" else [args.name]
    _check_bench_options(args, names)
    for name in names:
        results[name] = _run_bench(name, args)
    result = results if args.name == "all" else results[args.name]
    print(json.dumps(result, indent=None if args.json else 2, sort_keys=True))
    return 0


BENCHES = ["video", "anchors", "loader", "e2e"]
# Not in ``bench all``: ``scale`` plans 48,508 segments, ``plan`` projects a full build from measurements.
# export: builds a sample set, exports it with 1 and 2 workers; stages: each stage in a build vs alone
EXTRA_BENCHES = ["scale", "plan", "export", "stages"]
# What ``sample-data --only`` takes: datasets and the folders their logs go in; gnm, fleet_long and
# the release layouts (each one dataset, in a folder of its name) only on request.
SAMPLE_DATASETS = [
    "fleet",
    "fleet_long",
    "scand",
    "scand_jackal",
    "scand_spot",
    "sacson",
    "gnm",
    "gnm_processed",
    *SAMPLE_RELEASES,
]


def _run_bench(name: str, args: argparse.Namespace) -> dict:
    quick, build = args.quick, args.build
    if name == "video":
        from fleetdata.bench.video import run_bench as video_bench

        return video_bench(quick=quick)
    if name == "anchors":
        from fleetdata.bench.anchors import FULL_SIZES, QUICK_SIZES
        from fleetdata.bench.anchors import run_bench as anchors_bench

        if args.n is not None:
            return anchors_bench(sizes=(args.n,), cluster=args.cluster)
        return anchors_bench(sizes=QUICK_SIZES if quick else FULL_SIZES, cluster=args.cluster)
    if name == "loader":
        from fleetdata.bench.loader import run_bench as loader_bench

        if build is not None and not Path(build, "frames").is_dir():
            raise CliError(f"{build}: no frames/ folder (build up to the samples stage first)")
        return loader_bench(build_dir=build, quick=quick)
    if name == "e2e":
        from fleetdata.bench.e2e import run_bench as e2e_bench
        from fleetdata.bench.e2e import run_sizes

        return e2e_bench(quick=quick) if args.sizes is None else run_sizes(args.sizes)
    if name == "scale":
        from fleetdata.bench.scale import run_bench as scale_bench

        return scale_bench(**({} if args.segments is None else {"segments": args.segments}), quick=quick)
    if name == "export":
        from fleetdata.bench.export import run_bench as export_bench

        return export_bench(quick=quick)
    if name == "stages":
        from fleetdata.bench.stages import run_bench as stages_bench

        return stages_bench(quick=quick)
    if name == "plan":
        from fleetdata.bench.plan import run_bench as plan_bench

        try:
            return plan_bench(
                hours=args.hours, workers=args.workers, quick=quick, measured=args.measured, groups=args.groups
            )
        except ValueError as exc:  # an unusable --measured file
            raise CliError(str(exc)) from exc
    raise CliError(f"unknown benchmark {name!r}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="fleetdata", description="Build navigation-policy training data from robot logs.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("sample-data", help="write realistic synthetic logs (SCAND, SACSoN, fleet MCAP) with truth")
    p.add_argument("out", help="output folder (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="random seed; same seed, same bytes (default 0)")
    p.add_argument("--minutes", type=_positive_float, default=1.0, help="minutes of logs per source kind (default 1)")
    p.add_argument("--width", type=_even_size, default=1920, help="fleet video width in pixels (default 1920)")
    p.add_argument("--height", type=_even_size, default=1080, help="fleet video height in pixels (default 1080)")
    p.add_argument("--workers", type=int, default=0, help="processes (default: one per core)")
    p.add_argument(
        "--only",
        nargs="+",
        choices=SAMPLE_DATASETS,
        metavar="DATASET",
        help=f"only these datasets' logs ({', '.join(SAMPLE_DATASETS)}; default: the fleet, scand and sacson)",
    )
    p.add_argument(
        "--h264-bframes",
        type=int,
        choices=range(17),
        default=0,
        metavar="N",
        help="fleet video with N B-frames (B-pyramid, open GOP) like a phone camera "
        "(0-16; default 0: no B-frames, like a robot's encoder)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty folder it did not make (still never replacing a file it did not write)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sample_data)

    root_help = "read every source of the spec under this folder or URL instead of its own root"
    p = sub.add_parser("ingest", help="ingest a build spec's sources into episodes, timelines and quarantine")
    p.add_argument("spec", help="build spec YAML, e.g. dags/specs/demo.yaml")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--root", help=root_help)
    p.add_argument("--strict", action="store_true", help="exit 1 if anything was quarantined")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser(
        "build",
        help="run a build spec's stage graph on dask (incremental, resumable)",
        description="Run a build spec's stage graph on dask (incremental, resumable). The closing summary "
        "counts quarantine rows per reason with the files that have most, and warns about a dataset with no "
        "train episode. Exit status 1 when a task failed, when a dataset of the spec yielded no episode "
        "(e.g. a mistyped topic quarantines every log as missing_topic), or with --strict when anything was "
        "quarantined; 2 for a usage error.",
    )
    p.add_argument("spec", help="build spec YAML, e.g. dags/specs/demo.yaml")
    p.add_argument("--out", required=True, help="build folder or object-store URL, e.g. build/demo, s3://bucket/demo")
    p.add_argument("--root", help=root_help)
    p.add_argument("--scheduler", help="address of an existing dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--workers", type=_positive_int, help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--product", choices=["pretrain", "fleet_sft", "preferences"], help="default: spec's, else pretrain")
    p.add_argument("--until", help="stop after this stage, e.g. anchors or shards")
    p.add_argument("--strict", action="store_true", help="exit 1 if anything was quarantined")
    p.add_argument(
        "--rehash",
        action="store_true",
        help="read every source and done task's files again (default: trust unchanged size+mtime/ETag)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar (there is none when stderr is not a terminal)")
    p.set_defaults(func=cmd_build)

    p = sub.add_parser("report", help="write BUILD/report/index.html: plots and tables of what is in a build")
    p.add_argument("build", help="build folder")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("validate", help="re-check a build against its manifest and the schemas")
    p.add_argument("build", help="build folder or object-store URL")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("eval", help="open-loop metrics of predictions on a build's eval split (minADE, mAP, ...)")
    p.add_argument("build", help="build folder")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument(
        "--predictor",
        help="a reference predictor: constant_velocity, nearest_anchor or anchor_prior (docs/evaluation.md)",
    )
    which.add_argument("--predictions", metavar="FILE", help="Parquet file of K candidates per sample key (docs)")
    p.add_argument("--split", default="eval", help="split to evaluate (default eval)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("interventions", help="IR and NIR of a build's fleet logs per robot, day and segment")
    p.add_argument("build", help="build folder")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=cmd_interventions)

    p = sub.add_parser("export", help="write a build in another project's dataset format")
    p.add_argument("format", choices=["lerobot"], help="lerobot: a LeRobot v3.0 dataset")
    p.add_argument("build", help="build folder")
    p.add_argument("out", help="output folder (must be empty or absent unless --overwrite)")
    p.add_argument("--split", default="train", help="split to export, or 'all' (default train)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=_positive_int, help="processes writing files (default: one per CPU; same bytes)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("show", help="draw one sample: its newest frame with the future trajectory projected")
    p.add_argument("build", help="build folder")
    p.add_argument("sample_key", help="<episode_id>_<tick:06d>, e.g. from a predictions file or a chunk's target_ticks")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("check-table", help="validate a Parquet file against a table schema in schemas/")
    p.add_argument("table", help="table name, e.g. episodes, timeline, samples")
    p.add_argument("file", help="Parquet file")
    p.set_defaults(func=cmd_check_table)

    p = sub.add_parser("bench", help="benchmarks; each prints one JSON object of side-by-side ratios")
    p.add_argument("name", choices=["all", *BENCHES, *EXTRA_BENCHES], help="which benchmark ('all': not scale, plan)")
    p.add_argument("--json", action="store_true", help="compact one-line JSON")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    p.add_argument(
        "--build", metavar="BUILD", help="loader: take a build's frames/ and samples/ instead of synthetic data"
    )
    p.add_argument("--n", type=_count, help="anchors: one size, e.g. 2e7 (SideWalks-300's sample count)")
    p.add_argument("--segments", type=_count, help="scale: synthetic segments (default: SideWalks-300's 48508)")
    p.add_argument("--hours", type=_positive_float, default=300.0, help="plan: hours of video to build (default 300)")
    p.add_argument("--workers", type=_positive_int, default=64, help="plan: dask workers (default 64)")
    p.add_argument(
        "--measured",
        metavar="JSON",
        action="append",
        help="plan: a saved `bench e2e --sizes A,B --json` (or `bench all`) output, with `scale` and `anchors` "
        "beside it; repeat it for several files (e.g. two e2e sizes)",
    )
    p.add_argument("--groups", type=_positive_int, help="plan: shard groups (default: shards.groups' default, 64)")
    p.add_argument(
        "--cluster",
        action="store_true",
        help="anchors: also fit the smallest size on a 2-worker LocalCluster (in-process vs cluster, same bytes)",
    )
    p.add_argument("--sizes", type=_sizes, help="e2e: minutes of sample video per run, e.g. 1,4 (for bench plan)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code = args.func(args)
        sys.stdout.flush()  # a reader that went away (`| head`) shows here, not at exit
        return code
    except BrokenPipeError:
        # Python's documented way (library/signal, "Note on SIGPIPE"): stdout to devnull, so the
        # interpreter's own flush at exit does not raise again, and exit status 1
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except ModuleNotFoundError as exc:
        if (exc.name or "fleetdata").split(".")[0] == "fleetdata":
            raise
        # The core install (pip install fleetdata) reads shards; the other verbs need the pipeline.
        print(
            f"fleetdata: error: `fleetdata {args.command}` needs {exc.name}, which the core install does not "
            "include: pip install 'fleetdata[build]'",
            file=sys.stderr,
        )
        return 2
    except CliError as exc:
        message = " ".join(str(exc).split())  # one line, whatever the library's message held
        print(f"fleetdata: error: {message}", file=sys.stderr)
        return 2 if isinstance(exc, UsageError) else 1
    except KeyboardInterrupt:
        print("fleetdata: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
