"""`i2ploc data ...`: generate, prepare, check and inspect datasets."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from orchestrator.cli.common import WORLD_STAMP, Preset, QuietOpt, group, quiet_logging, world_stamp
from orchestrator.data.layout import DEFAULT_LAYOUT, WorldLayout
from orchestrator.log import stdout_console

if TYPE_CHECKING:  # synth imports open3d: only load it when a data command runs
    from orchestrator.data.prepare import PrepareReport
    from orchestrator.data.synth import SynthSummary

app = group(help="Generate, prepare, check and inspect datasets.")


class Panorama(StrEnum):
    rendered = "rendered"
    stitch = "stitch"


def synth_table(summary: SynthSummary) -> Table:
    """The rich table of a SynthSummary (pure: no printing)."""
    table = Table(title=f"synthetic dataset: {summary.out} (preset {summary.preset}, seed {summary.seed})")
    for col in ("sequence", "style", "split", "frames", "driven", "loop", "seconds"):
        table.add_column(col, justify="left" if col in ("sequence", "style", "split") else "right")
    for s in summary.sequences:
        table.add_row(s.name, s.style, summary.splits.get(s.name, "-"), str(s.frames), f"{s.length_m:.0f} m",
                      f"{s.loop_m:.0f} m", f"{s.seconds:.1f}")
    table.caption = (f"raw KITTI-360 tree {summary.raw}: {summary.raw_bytes / 1e6:.0f} MB; "
                     f"{'prepared' if summary.prepared else 'not prepared'}; total {summary.seconds:.0f} s")
    return table


@app.command("synth")
def synth(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder: raw/ (KITTI-360 layout) + the prepared dataset.")],
    preset: Annotated[Preset, typer.Option("--preset", "-p", help="Render sizes (as the model presets).")] = Preset.tiny,
    sequences: Annotated[int, typer.Option("--sequences", "-n", min=1, help="Sequences (worlds); the last 2 x --eval-sequences are val then test.")] = DEFAULT_LAYOUT.sequences,
    seed: Annotated[int, typer.Option("--seed", help="World seed: the same seed gives the same bytes.")] = 0,
    frames: Annotated[int, typer.Option("--frames", min=4, help="Frames per training sequence (every sequence with --raw-only).")] = DEFAULT_LAYOUT.frames,
    eval_frames: Annotated[int, typer.Option("--eval-frames", min=4, help="Frames per validation / test sequence.")] = DEFAULT_LAYOUT.eval_frames,
    eval_sequences: Annotated[int, typer.Option("--eval-sequences", min=1, help="Sequences per evaluation split (2: one urban, one highway).")] = DEFAULT_LAYOUT.eval_sequences,
    train_spacing: Annotated[float, typer.Option("--train-spacing", min=0.1, help="Mean metres between training frames (evaluation frames: the preset's).")] = DEFAULT_LAYOUT.train_spacing,
    panorama: Annotated[Panorama, typer.Option("--panorama", help="Images of the prepared dataset: rendered (direct) or stitch (from the fisheyes).")] = Panorama.rendered,
    raw_only: Annotated[bool, typer.Option("--raw-only", help="Write only raw/; do not prepare.")] = False,
    workers: Annotated[int, typer.Option("--workers", "-w", min=0, help="Processes (0: one per core).")] = 0,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing raw/ and prepared dataset.")] = False,
    quiet: QuietOpt = False,
) -> None:
    """Generate procedural street worlds ray-cast into KITTI-360's layout, then prepare them.

    The defaults make the default world (the demo's): 12 short training worlds, 2 long validation and
    2 long test worlds (one urban, one highway each)."""
    from orchestrator.data.synth import synthesize
    from orchestrator.preflight import check_writable
    from orchestrator.util import atomic_write

    quiet_logging(quiet)
    check_writable(out, what=f"--out {out}")
    layout = WorldLayout(sequences=sequences, frames=frames, eval_frames=eval_frames, eval_sequences=eval_sequences,
                         train_spacing=train_spacing)
    summary = synthesize(out=out, preset=preset.value, seed=seed, prepare=not raw_only, panorama=panorama.value,
                         overwrite=overwrite, workers=workers, **layout.synth_kwargs())
    if summary.prepared:  # what `i2ploc demo` compares before it reuses a folder (see common.world_stamp)
        atomic_write(Path(out) / WORLD_STAMP, world_stamp(preset=preset.value, seed=seed, layout=layout.synth_kwargs(),
                                                          panorama=panorama.value))
    stdout_console.print(synth_table(summary))


# --------------------------------------------------------------------------- prepare / check / inspect

prepare_app = group(help="Convert a raw KITTI-360 or KITTI odometry tree into the prepared format.")
app.add_typer(prepare_app, name="prepare")

RootOpt = Annotated[Path, typer.Option("--root", "-r", help="The raw dataset's root folder.")]
PreparedOutOpt = Annotated[Path, typer.Option("--out", "-o", help="Folder for the prepared dataset.")]
SplitOpt = Annotated[
    list[str] | None,
    typer.Option("--split", help="SEQUENCE=train|val|test (repeatable); only the named sequences are prepared. "
                                 "Default: the paper's split."),
]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Replace an existing prepared dataset in --out.")]
WorkersOpt = Annotated[int | None, typer.Option("--workers", "-w", min=0, help="Processes preparing sequences side by "
                                                "side (default: one per available CPU; 0 or 1: one process).")]


def _parse_splits(items: list[str] | None) -> dict[str, str] | None:
    from orchestrator.errors import UserError

    if not items:
        return None
    out: dict[str, str] = {}
    for item in items:
        name, sep, split = item.partition("=")
        if not sep or not name or split not in ("train", "val", "test"):
            raise UserError(f"--split {item!r}: expected SEQUENCE=train|val|test")
        out[name] = split
    return out


def prepare_table(report: PrepareReport) -> Table:
    """The rich table of a PrepareReport (pure: no printing)."""
    table = Table(title=f"prepared dataset: {report.out}")
    for col in ("sequence", "split", "frames", "queries", "database"):
        table.add_column(col, justify="left" if col in ("sequence", "split") else "right")
    for name, s in report.sequences.items():
        table.add_row(name, s["split"], str(s["frames"]), str(s["queries"]), str(s["frames"] - s["queries"]))
    table.caption = f"{len(report.skipped)} frame(s) skipped (listed in dataset.yaml `skipped`)"
    return table


@prepare_app.command("kitti360")
def prepare_kitti360_cmd(
    root: RootOpt,
    out: PreparedOutOpt,
    perspective: Annotated[bool, typer.Option("--perspective", help="Use rectified image_00 instead of stitching "
                                                                    "the image_02/03 fisheyes into panoramas.")] = False,
    rendered: Annotated[bool, typer.Option("--rendered", help="Use the panoramas a synthetic root renders directly "
                                                              "(data_2d_pano).")] = False,
    split: SplitOpt = None,
    height: Annotated[int | None, typer.Option("--height", min=1, help="Stored image height (width follows: "
                                                                       "2 x height for panoramas).")] = None,
    overwrite: OverwriteOpt = False,
    workers: WorkersOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """KITTI-360 (or `data synth`'s raw/ tree): panoramas, 40 x 40 m submaps, query/database every 3 m."""
    from orchestrator.data.prepare import prepare_kitti360
    from orchestrator.errors import UserError
    from orchestrator.preflight import check_writable

    quiet_logging(quiet)
    check_writable(out, what=f"--out {out}")

    if perspective and rendered:
        raise UserError("--perspective and --rendered exclude each other")
    mode = "perspective" if perspective else "rendered" if rendered else "stitch"
    size = None
    if height is not None:
        if mode == "perspective":
            raise UserError("--height applies to panoramas; perspective images keep the camera's size")
        size = (height, 2 * height)
    report = prepare_kitti360(root=root, out=out, panorama=mode, splits=_parse_splits(split), image_size=size,
                              overwrite=overwrite, workers=workers)
    stdout_console.print(prepare_table(report))


@prepare_app.command("kitti")
def prepare_kitti_cmd(
    root: RootOpt,
    out: PreparedOutOpt,
    split: SplitOpt = None,
    overwrite: OverwriteOpt = False,
    workers: WorkersOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """KITTI odometry: image_2 queries, raw Velodyne scans as the database, Tr from calib.txt."""
    from orchestrator.data.prepare import prepare_kitti
    from orchestrator.preflight import check_writable

    quiet_logging(quiet)
    check_writable(out, what=f"--out {out}")

    report = prepare_kitti(root=root, out=out, splits=_parse_splits(split), overwrite=overwrite, workers=workers)
    stdout_console.print(prepare_table(report))


@app.command("check")
def check(
    directory: Annotated[Path, typer.Argument(metavar="DIR", help="A prepared dataset folder.")],
) -> None:
    """List every problem of a prepared dataset (missing/unreadable files, wrong sizes, bad rows); exit 2 if any."""
    from orchestrator.data.check import check_dataset
    from orchestrator.errors import DataError

    problems = check_dataset(directory)
    for p in problems:
        stdout_console.print(str(p), markup=False, highlight=False, soft_wrap=True)
    if problems:
        raise DataError(f"{directory}: {len(problems)} problem(s) found (paths above are relative to it)")
    stdout_console.print(f"{directory}: no problems found", markup=False, highlight=False, soft_wrap=True)


@app.command("inspect")
def inspect(
    directory: Annotated[Path, typer.Argument(metavar="DIR", help="A prepared dataset folder.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG to write.")] = Path("preview.png"),
    sequence: Annotated[str | None, typer.Option("--sequence", help="Sequence (default: the first val/test one).")] = None,
    frame: Annotated[int | None, typer.Option("--frame", help="Frame (default: the sequence's first query).")] = None,
) -> None:
    """A picture of one frame: its image, its submap from above and the trajectory with its positives.

    The submap is coloured by height; the trajectory marks queries, database frames and the frame's positives."""
    from orchestrator.data.preview import render_preview
    from orchestrator.errors import UserError
    from orchestrator.preflight import check_output_file

    check_output_file(out, what="--out")
    try:
        path = render_preview(root=directory, out=out, sequence=sequence, frame=frame)
    except OSError as err:  # the folder checked above went away, the disk is full, ...
        raise UserError(f"--out {out}: cannot write ({err.strerror or type(err).__name__})") from None
    stdout_console.print(f"wrote {path}", markup=False, highlight=False, soft_wrap=True)
