"""The `dpr-data` command: one subcommand per dataclass, one function call each, one-line errors.

    dpr-data make-sample DIR                 a small ScanNet-layout source (no licence needed)
    dpr-data build-scannet SOURCE OUT        ScanNet scans -> shards + manifest + index
    dpr-data collect-demos --task T --out OUT   expert rollouts in ManiSkill -> BC shards in OUT/<task>
    dpr-data convert-demos FILE.h5 --out OUT    ManiSkill 2/3 trajectory files -> the same shards
    dpr-data bench-loader PATH --kind pretrain|bc   where a loader spends its time
    dpr-data verify OUT                      re-hash, decode and count everything
    dpr-data inspect OUT                     summary of a manifest
    dpr-data card OUT [--check]              write (or check) OUT/README.md, a Hugging Face dataset card
    dpr-data publish OUT DEST                copy + verify to a folder, an fsspec URL or hf://datasets/OWNER/NAME
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

from tyro.conf import Positional, subcommand

from .command import cli_main, error_line
from .errors import ConfigError, DprDataError
from .loaders.bench_config import BenchLoader
from .maniskill.config import CollectDemosConfig, ConvertDemosConfig
from .scannet.config import BuildScanNetConfig
from .storage import as_path


@dataclass(frozen=True)
class MakeSample:
    """Write a small ScanNet-layout source: procedural scenes as .sens files (JPEG colour, zlib depth)."""

    dir: Positional[Path]
    """Folder to write SOURCE/scans/<scene>/<scene>.sens into."""
    frames: int = 60
    """Frames per scene."""
    seed: int = 0
    """Seed of the procedural scenes."""
    depth_noise: Literal["none", "sensor"] = "none"
    """Depth as rendered (smooth planes), or with a structured-light sensor's noise (axial noise growing with
    depth, inverse-depth quantisation, no reading at depth edges, 2% dropped), as real scans have."""


@dataclass(frozen=True)
class Verify:
    """Re-hash every shard against the manifest, decode every sample, check the counts."""

    out: Positional[str]
    """A folder written by a dpr-data build, or its URL (s3://...)."""


@dataclass(frozen=True)
class Inspect:
    """Print a summary of a build's manifest (splits, samples, bytes, drops by reason)."""

    out: Positional[Path]
    """A folder written by a dpr-data build."""
    preview: Path | None = None
    """Also write a PNG contact sheet of a few samples here (RGB beside colour-mapped depth)."""


@dataclass(frozen=True)
class Card:
    """Write OUT/README.md, a Hugging Face dataset card (+ OUT/samples.png), or check an existing one."""

    out: Positional[Path]
    """A folder written by a dpr-data build (for demos: OUT/<task>)."""
    check: bool = False
    """Check the card instead: its numbers against the manifest, its enum fields against the Hub's values."""
    samples: int = 4
    """Rows of the sample grid."""
    pretty_name: str | None = None
    """The card's title (default: from the kind and the task)."""

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ConfigError(f"--samples must be >= 1, got {self.samples}")


@dataclass(frozen=True)
class Publish:
    """Copy a build and its card to DEST, verifying every copy's sha256; a corrupt copy is refused."""

    out: Positional[Path]
    """A folder written by a dpr-data build, with its card (dpr-data card OUT)."""
    dest: Positional[str]
    """A local folder, any fsspec URL (s3://..., memory://...), or hf://datasets/OWNER/NAME."""


Command = Union[
    Annotated[MakeSample, subcommand("make-sample")],
    Annotated[BuildScanNetConfig, subcommand("build-scannet")],
    Annotated[CollectDemosConfig, subcommand("collect-demos")],
    Annotated[ConvertDemosConfig, subcommand("convert-demos")],
    Annotated[BenchLoader, subcommand("bench-loader")],
    Annotated[Verify, subcommand("verify")],
    Annotated[Inspect, subcommand("inspect")],
    Annotated[Card, subcommand("card")],
    Annotated[Publish, subcommand("publish")],
]


def _err(msg: str) -> None:
    error_line("dpr-data", msg)


def run(cmd) -> int:
    """Run one parsed command; returns the exit code."""
    if isinstance(cmd, MakeSample):
        from .scannet.sample import make_sample

        scenes = make_sample(cmd.dir, frames=cmd.frames, seed=cmd.seed, depth_noise=cmd.depth_noise)
        print(f"wrote {len(scenes)} scenes to {cmd.dir}: {', '.join(scenes)}")
        return 0
    if isinstance(cmd, BuildScanNetConfig):
        from .scannet.build import build_scannet

        report = build_scannet(cmd)
        for msg in report.errors:
            _err(msg)
        if report.up_to_date:
            print(f"{report.out}: up to date (all shards match the manifest)")
        else:
            n = {s: r.num_samples for s, r in report.manifest.splits.items()}
            print(f"{report.out}: " + ", ".join(f"{s} {k} samples" for s, k in n.items())
                  + (f"; {len(report.errors)} scene(s) failed" if report.errors else ""))
        return 1 if report.errors else 0
    if isinstance(cmd, (CollectDemosConfig, ConvertDemosConfig)):
        if isinstance(cmd, CollectDemosConfig):
            from .maniskill.collect import collect_demos as run_demos
        else:
            from .maniskill.convert import convert_demos as run_demos
        m = run_demos(cmd)
        extra = m.model_extra
        print(f"{as_path(cmd.out) / extra['task']}: " + ", ".join(f"{s} {r.num_samples} steps" for s, r in m.splits.items())
              + f"; {extra['trajectories']} trajectories, success rate {extra['success_rate']:.0%}")
        return 0
    if isinstance(cmd, BenchLoader):
        from .loaders.doctor import report

        try:
            print(report(cmd))
        except ValueError as e:  # a split too small for the batch, no stats.json, ...
            raise DprDataError(str(e)) from None
        return 0
    if isinstance(cmd, Verify):
        from .shards.verify import verify

        report = verify(cmd.out, progress=sys.stderr.isatty())
        for p in report.problems:
            _err(p)
        print(f"{cmd.out}: {report.shards} shards, {report.samples} samples, "
              f"{'OK' if report.ok else f'{len(report.problems)} problem(s)'}")
        return 0 if report.ok else 1
    if isinstance(cmd, Inspect):
        from .shards.inspect import summarize
        from .shards.preview import check_preview_path

        if cmd.preview is not None:
            check_preview_path(cmd.preview)  # before the summary: a bad --preview is the only line printed
        print(summarize(cmd.out))
        if cmd.preview is not None:
            from .shards.preview import write_preview

            print(f"preview: {write_preview(cmd.out, cmd.preview)}")
        return 0
    if isinstance(cmd, Card):
        if cmd.check:
            from .cards.check import check_card

            problems = check_card(cmd.out)
            for p in problems:
                _err(p)
            print(f"{cmd.out / 'README.md'}: {f'{len(problems)} problem(s)' if problems else 'OK'}")
            return 1 if problems else 0
        from .cards.card import write_card

        print(f"wrote {write_card(cmd.out, samples=cmd.samples, pretty_name=cmd.pretty_name)}")
        return 0
    if isinstance(cmd, Publish):
        from .cards.publish import publish

        r = publish(cmd.out, cmd.dest)
        print(f"{cmd.dest}: {len(r.files)} files, {r.num_bytes} bytes, sha256 verified")
        return 0
    raise AssertionError(cmd)


def main(argv: list[str] | None = None) -> int:
    return cli_main("dpr-data", Command, run, argv=argv, errors=(DprDataError,),
                    interrupted="rerun the same command to resume")


if __name__ == "__main__":
    sys.exit(main())
