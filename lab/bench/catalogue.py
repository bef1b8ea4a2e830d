"""Every benchmark method by name: OpenCV's, the registered LLFE models and the peers."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from lab.bench import peers as peer_module
from lab.bench.methods import (
    OPENCV_METHODS,
    PEER_METHODS,
    Method,
    OpenCVMethod,
    Skipped,
    llfe_methods,
)
from models.registry import MODELS

log = logging.getLogger(__name__)


def known_method_names() -> tuple[str, ...]:
    return ("llfe", *sorted(MODELS), *OPENCV_METHODS, *PEER_METHODS)


def build_methods(requested: Sequence[str] | None, model_paths: Sequence[Path] = (),
                  threads: int | None = None) -> tuple[list[Method], list[Skipped]]:
    """Methods for names such as ``["llfe", "sift", "xfeat"]`` (None or "all": everything).

    "llfe" means every registered model plus the ``--model`` files. Peers that are not
    installed are skipped with the reason, never an error.
    """
    names = list(requested) if requested else ["all"]
    if "all" in names:
        names = ["llfe", *OPENCV_METHODS, *PEER_METHODS]
    unknown = [n for n in names if n not in known_method_names()]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; known: {', '.join(known_method_names())}")
    methods: list[Method] = []
    skipped: list[Skipped] = []
    llfe_names = [n for n in MODELS if n in names or "llfe" in names]
    if llfe_names or model_paths:
        m, s = llfe_methods(llfe_names, model_paths, threads)
        methods += m
        skipped += s
    for n in OPENCV_METHODS:
        if n in names:
            try:
                methods.append(OpenCVMethod(n))
            except ImportError as exc:
                skipped.append(Skipped(n, str(exc)))
                log.warning("skipping %s: %s", n, exc)
    peers = [n for n in PEER_METHODS if n in names]
    if peers:
        m, s = peer_module.build(peers, threads)
        methods += m
        skipped += s
    return methods, skipped
