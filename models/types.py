"""Frozen value objects passed between pipeline stages."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class DenseDescriptors:
    """A dense descriptor map of an image (``models.runtime.LLFEModel.dense`` output).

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
class Features:
    """Sparse local features of one image.

    Attributes:
        xy: (N, 2) float32 subpixel keypoint positions (x = column, y = row), origin at the
            top-left pixel *corner* (pixel centres are at +0.5).
        scores: (N,) float32 detector scores in [0, 1], sorted in decreasing order.
        descriptors: (N, D) float32 L2-normalised descriptors.
        image_size: (width, height) of the image the features come from.
    """

    xy: NDArray[np.float32]
    scores: NDArray[np.float32]
    descriptors: NDArray[np.float32]
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def subset(self, index: NDArray[np.intp] | NDArray[np.bool_]) -> Features:
        """Features selected by an index array or boolean mask."""
        return Features(self.xy[index], self.scores[index], self.descriptors[index],
                        self.image_size)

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
