"""CLI sub-commands, one module each."""

import argparse
from collections.abc import Callable

from models.multiscale import (
    DESCRIPTOR_SCALE_PRESETS,
    SCALE_PRESETS,
    SINGLE_SCALE,
    parse_descriptor_scales,
    parse_scales,
)
from models.tta import NO_TTA, TTA_CHOICES


def _argument_type(parse: Callable[[str], tuple[float, ...]],
                   ) -> Callable[[str], tuple[float, ...]]:
    """An argparse ``type`` from a parser that raises ``ValueError`` naming the problem."""
    def convert(text: str) -> tuple[float, ...]:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return convert


scales_arg = _argument_type(parse_scales)
"""argparse ``type`` for ``--extract-scales``: a preset or comma-separated factors."""
descriptor_scales_arg = _argument_type(parse_descriptor_scales)
"""argparse ``type`` for ``--descriptor-scales``: a preset or factors that include 1."""


def add_extract_scales(p: argparse.ArgumentParser,
                       default: tuple[float, ...] | None = SINGLE_SCALE) -> None:
    """The ``--extract-scales`` option (``models.multiscale``), shared by the commands."""
    p.add_argument("--extract-scales", type=scales_arg, default=default, metavar="SCALES",
                   help="run the network on resized copies and merge the keypoints: a preset "
                        f"({', '.join(SCALE_PRESETS)}) or factors such as 1.41,1,0.71 "
                        "(default: single; multi costs about 3× the time, docs/BENCHMARKS.md)")


def add_heatmap_tta(p: argparse.ArgumentParser, default: int | None = NO_TTA,
                    flag: str = "--heatmap-tta", what: str = "") -> None:
    """The ``--heatmap-tta`` option (``models.tta``), shared by the commands; ``flag`` and
    ``what`` (e.g. "the tiles: ") name a second one."""
    p.add_argument(flag, type=int, choices=TTA_CHOICES, default=default, metavar="N",
                   help=f"{what}average the detector heatmap over N flipped/transposed copies "
                        f"({', '.join(map(str, TTA_CHOICES))}; default 1 = off); each copy "
                        "costs one more network pass (docs/BENCHMARKS.md, session 9)")


def add_frame_descriptor_scales(p: argparse.ArgumentParser, what: str = "") -> None:
    """The ``--frame-descriptor-scales`` option: frames described at a subset of
    ``--descriptor-scales`` (the service's ``IRFIX_FRAME_DESCRIPTOR_SCALES``); ``what`` starts
    its help."""
    p.add_argument("--frame-descriptor-scales", type=descriptor_scales_arg, default=None,
                   metavar="SCALES",
                   help=f"{what}describe the frames (queries) at these of --descriptor-scales "
                        "only, the references at all of them (IRFIX_FRAME_DESCRIPTOR_SCALES; "
                        "default: all of them)")


def add_descriptor_scales(p: argparse.ArgumentParser) -> None:
    """The ``--descriptor-scales`` option (scale-set descriptors, ``models.multiscale``)."""
    p.add_argument("--descriptor-scales", type=descriptor_scales_arg, default=SINGLE_SCALE,
                   metavar="SCALES",
                   help="also describe every keypoint on resized copies and match by the best "
                        "pair at neighbouring scales: a preset "
                        f"({', '.join(DESCRIPTOR_SCALE_PRESETS)}; set3 = 0.71,1,1.41) or "
                        "factors including 1 (default: single; set3 costs about 3.5× the "
                        "network time, docs/BENCHMARKS.md)")
