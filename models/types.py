"""Frozen value objects passed between pipeline stages."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class DenseDescriptors:
    """A dense descriptor map kept beside sparse features (for ``models.subpixel``).

    Attributes:
        values: (D, h, w) float32 descriptors, possibly coarser than the image:
            image pixel-corner coordinate x maps to map coordinate x·w/W − 0.5 (the
            convention of bilinear upsampling with align_corners=False).
        image_size: (W, H) of the image the map describes.
    """

    values: NDArray[np.floating]
    image_size: tuple[int, int]

    @property
    def scale(self) -> tuple[float, float]:
        """(w / W, h / H): map pixels per image pixel."""
        return (self.values.shape[2] / self.image_size[0],
                self.values.shape[1] / self.image_size[1])


@dataclass(frozen=True)
class ScaleDescriptors:
    """Each keypoint described again on resized copies of its image (``models.multiscale``'s
    scale-set descriptors): the matcher compares two keypoints by their most similar pair of
    descriptions at nearby scales, so a keypoint matches its partner in a magnified image.

    Attributes:
        scales: (S,) distinct resize factors, in increasing order; one of them is 1 (that
            block equals ``Features.descriptors``).
        values: (S, N, D) L2-normalised descriptors, block ``i`` at ``scales[i]`` (float32;
            float16 inside a tile cache).
        xy: (S, N, 2) float32 positions of the same keypoints relocalised on each copy's
            heatmap (the nearest peak, subpixel), in the image's pixels; block ``i`` at
            ``scales[i]``, the block at 1 equals ``Features.xy``. None when not computed
            (caches written before session 14): the matcher then uses ``Features.xy``.
    """

    scales: tuple[float, ...]
    values: NDArray[np.floating]
    xy: NDArray[np.float32] | None = None

    def subset(self, index: NDArray[np.intp] | NDArray[np.bool_]) -> ScaleDescriptors:
        """The same scales for the keypoints selected by ``index``."""
        return ScaleDescriptors(self.scales, self.values[:, index],
                                None if self.xy is None else self.xy[:, index])

    def mapped(self, fn: Callable[[NDArray[np.float32]], NDArray[np.float32]],
               ) -> ScaleDescriptors:
        """The same descriptors with every block of positions passed through ``fn``
        ((N, 2) → (N, 2), e.g. a change of pixel frame)."""
        if self.xy is None:
            return self
        return ScaleDescriptors(self.scales, self.values, np.stack([fn(b) for b in self.xy]))


@dataclass(frozen=True)
class Features:
    """Sparse local features of one image.

    Attributes:
        xy: (N, 2) float32 subpixel keypoint positions (x = column, y = row), origin at the
            top-left pixel *corner* (pixel centres are at +0.5).
        scores: (N,) float32 detector scores in [0, 1], sorted in decreasing order.
        descriptors: (N, D) float32 L2-normalised descriptors.
        image_size: (width, height) of the image the features come from.
        dense: the dense descriptor map they were sampled from, when the extractor was asked
            to keep it (never cached or serialised; None otherwise).
        scale_set: the keypoints' descriptors at several scales, when the extractor was
            asked for them (``ScaleDescriptors``; the tile cache and ``irfix extract``'s npz
            store them; None otherwise).
    """

    xy: NDArray[np.float32]
    scores: NDArray[np.float32]
    descriptors: NDArray[np.float32]
    image_size: tuple[int, int]
    dense: DenseDescriptors | None = field(default=None, compare=False, repr=False)
    scale_set: ScaleDescriptors | None = field(default=None, compare=False, repr=False)

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def subset(self, index: NDArray[np.intp] | NDArray[np.bool_]) -> Features:
        """Features selected by an index array or boolean mask."""
        scale_set = None if self.scale_set is None else self.scale_set.subset(index)
        return Features(self.xy[index], self.scores[index], self.descriptors[index],
                        self.image_size, self.dense, scale_set)

    def transformed(self, matrix: NDArray[np.float64]) -> NDArray[np.float64]:
        """Keypoints mapped through a 3×3 homography, shape (N, 2)."""
        pts = np.c_[self.xy.astype(np.float64), np.ones(len(self))]
        out = pts @ np.asarray(matrix, dtype=np.float64).T
        return out[:, :2] / out[:, 2:3]

    @staticmethod
    def empty(dim: int, image_size: tuple[int, int]) -> Features:
        """No features at all (e.g. an image that is entirely nodata)."""
        return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                        np.zeros((0, dim), np.float32), image_size)
