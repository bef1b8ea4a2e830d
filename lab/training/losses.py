"""LLFE training losses (paper §3.2), in torch.

Ground truth between images I and I' is a dense correspondence field ``corr`` (B, H, W, 2):
for every pixel centre (x, y) of I (OpenCV convention, pixel centres at integers) the position
of the same ground point in I', plus a bool ``valid`` (B, H, W). Homographies (stage 1) and
verified pseudo labels (stage 2) are both turned into this field.

What we implemented, and why (the paper's equations are loose in places):

* eq. 3, ``detector_cosine_loss``: F'_T is the heatmap of I' sampled at ``corr`` (bilinear).
  Both maps are cut into ``patch`` × ``patch`` windows with 50 % overlap; invalid pixels are
  zeroed in both; 1 − mean cosine over windows that are at least half valid.
* eq. 4, ``local_max_loss``: 1 − mean over overlapping windows of (max − mean). The paper
  prints the difference squared; the square has zero gradient at a flat heatmap — exactly the
  trivial solution the term exists to prevent — so we keep the unsquared form (as R2D2's
  "peaky" loss). Its window size sets the keypoint density.
* eq. 5, ``detector_loss`` = eq. 3 + μ (eq. 4 (I) + eq. 4 (I')).
* eq. 6–9, ``ap_descriptor_loss``: eq. 7–8 as printed average raw similarities, which is not an
  average precision. We implement the listwise AP the text describes (refs. 43–44): for each
  query descriptor of I (a grid of pixels), the candidates are descriptors of I' at the true
  correspondence and its ≤ ``pos_radius`` neighbours (positives), a ring of nearby positions
  ``neg_radii`` away (hard negatives) and the true correspondences of all other queries
  (distractors, at most ``max_distractors``). Similarities are ranked with a differentiable
  histogram (triangular bins on [−1, 1], as in Revaud et al., ICCV 2019) and the loss is
  1 − AP (eq. 9), averaged over queries.
* ``reprojection_loss`` (not in the paper; off unless a weight is given):
  eq. 3 compares heatmap *patches*, which a peak 1–2 px off still satisfies, so nothing in
  eq. 3–9 asks for keypoints that land on the same ground point to the pixel. This term
  mirrors inference (``models.keypoints``): NMS peaks of S (no gradient through the choice),
  the eq. 2 softargmax over the same window, their true position in I' (bilinear in
  ``corr``), the softargmax of S' over the window at that position; the loss is the mean
  distance between the two, in px. Gradients reach both heatmaps through the softargmax.
* ``peak_reprojection_loss`` (not in the paper; trains ``llfe-fast-fr``'s
  full-resolution detector head): ``reprojection_loss`` takes the softargmax of S' around
  the carried point wherever S' peaks, so a heatmap blurred there scores well although
  inference would not detect that point at all. Matching compares two *independent*
  detections, so here the target is S′'s own NMS peak nearest the carried point, within
  the NMS radius (chosen without gradient, then refined by the same softargmax); carried
  points without one are counted (``miss``), not penalised. The loss follows what MMA@1
  measures.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from models.keypoints import DetectorConfig

_INFERENCE = DetectorConfig()  # the keypoint settings reprojection_loss mirrors


def to_grid(corr: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates (…, 2) → grid_sample coordinates with align_corners=True."""
    gx = 2.0 * corr[..., 0] / max(width - 1, 1) - 1.0
    gy = 2.0 * corr[..., 1] / max(height - 1, 1) - 1.0
    return torch.stack([gx, gy], dim=-1)


def warp_to_first(x2: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
    """Sample a (B, C, H', W') map of I' at the (B, H, W, 2) correspondences → (B, C, H, W)."""
    grid = to_grid(corr, x2.shape[-2], x2.shape[-1])
    return F.grid_sample(x2, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def detector_cosine_loss(s1: torch.Tensor, s2: torch.Tensor, corr: torch.Tensor,
                         valid: torch.Tensor, patch: int = 16) -> torch.Tensor:
    """Eq. 3: 1 − mean patchwise cosine between S and S' warped onto I."""
    s2w = warp_to_first(s2, corr)
    m = valid[:, None].float()
    stride = patch // 2
    a = F.unfold(s1 * m, patch, stride=stride)
    b = F.unfold(s2w * m, patch, stride=stride)
    frac = F.unfold(m, patch, stride=stride).mean(dim=1)
    cos = (a * b).sum(dim=1) / (a.norm(dim=1) * b.norm(dim=1) + 1e-8)
    use = frac >= 0.5
    if not bool(use.any()):
        return s1.sum() * 0.0
    return 1.0 - cos[use].mean()


def local_max_loss(s: torch.Tensor, patch: int = 8) -> torch.Tensor:
    """Eq. 4 (unsquared, see module docstring): 1 − mean(max − mean) over windows."""
    stride = patch // 2
    peak = F.max_pool2d(s, patch, stride=stride)
    mean = F.avg_pool2d(s, patch, stride=stride)
    return 1.0 - (peak - mean).mean()


def detector_loss(s1: torch.Tensor, s2: torch.Tensor, corr: torch.Tensor, valid: torch.Tensor,
                  mu: float = 0.5, cos_patch: int = 16, max_patch: int = 8) -> torch.Tensor:
    """Eq. 5."""
    return (detector_cosine_loss(s1, s2, corr, valid, cos_patch)
            + mu * (local_max_loss(s1, max_patch) + local_max_loss(s2, max_patch)))


def _offsets(r_min: float, r_max: float, n_max: int | None = None) -> torch.Tensor:
    r = math.ceil(r_max)
    pts = [(dx, dy) for dy in range(-r, r + 1) for dx in range(-r, r + 1)
           if r_min <= math.hypot(dx, dy) <= r_max]
    offs = torch.tensor(pts, dtype=torch.float32)
    if n_max is not None and len(offs) > n_max:
        offs = offs[torch.linspace(0, len(offs) - 1, n_max).long()]
    return offs


def quantized_ap(scores: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor,
                 n_bins: int = 25) -> torch.Tensor:
    """Differentiable AP per row of (Q, M) similarities in [−1, 1].

    labels (Q, M) ∈ {0, 1}; weights (Q, M) ∈ {0, 1} drop ignored candidates.
    """
    centres = torch.linspace(1.0, -1.0, n_bins, device=scores.device)
    delta = 2.0 / (n_bins - 1)
    member = (1.0 - (scores[..., None] - centres).abs() / delta).clamp(min=0.0)
    member = member * weights[..., None]
    n_pos = (member * labels[..., None]).sum(dim=1)  # (Q, K)
    n_all = member.sum(dim=1)
    precision = n_pos.cumsum(dim=1) / (n_all.cumsum(dim=1) + 1e-8)
    recall = n_pos / ((labels * weights).sum(dim=1, keepdim=True) + 1e-8)
    return (precision * recall).sum(dim=1)


def ap_descriptor_loss(d1: torch.Tensor, d2: torch.Tensor, corr: torch.Tensor,
                       valid: torch.Tensor, step: int = 8, border: int = 8,
                       pos_radius: float = 1.5, neg_radii: tuple[float, float] = (5.0, 9.0),
                       n_bins: int = 25, max_distractors: int = 128,
                       generator: torch.Generator | None = None,
                       ) -> torch.Tensor:
    """Eq. 6–9: 1 − listwise average precision of query descriptors (see module docstring).

    d1, d2: (B, D, H, W) L2-normalised descriptors; corr (B, H, W, 2); valid (B, H, W).
    """
    batch, _, height, width = d1.shape
    device = d1.device
    pos_off = _offsets(0.0, pos_radius).to(device)
    neg_off = _offsets(neg_radii[0], neg_radii[1], n_max=32).to(device)
    offs = torch.cat([pos_off, neg_off])  # (P + R, 2)
    losses = []
    d1s, d2s = d1.unbind(0), d2.unbind(0)  # unbind: one gradient buffer, not one per slice
    for b in range(batch):
        start = torch.randint(0, step, (2,), generator=generator).tolist()
        ys = torch.arange(border + start[1], height - border, step, device=device)
        xs = torch.arange(border + start[0], width - border, step, device=device)
        qy, qx = torch.meshgrid(ys, xs, indexing="ij")
        qy, qx = qy.reshape(-1), qx.reshape(-1)
        keep = valid[b, qy, qx]
        if int(keep.sum()) < 8:
            continue
        qy, qx = qy[keep], qx[keep]
        q = d1s[b][:, qy, qx].T  # (Q, D)
        gt = corr[b, qy, qx]  # (Q, 2)
        n_q = gt.shape[0]
        local = gt[:, None] + offs[None]  # (Q, P + R, 2)
        pick = torch.randperm(n_q, generator=generator)[:max_distractors].to(device)
        pts = torch.cat([local.reshape(-1, 2), gt[pick]])  # distractors: other queries' gt
        inside = ((pts[:, 0] >= 0) & (pts[:, 0] <= width - 1)
                  & (pts[:, 1] >= 0) & (pts[:, 1] <= height - 1))
        grid = to_grid(pts, height, width)[None, None]  # (1, 1, N, 2)
        c = F.grid_sample(d2s[b][None], grid, mode="bilinear", align_corners=True)[0, :, 0]
        c = F.normalize(c, dim=0)  # (D, N)
        n_local = local.shape[1]
        c_local = c[:, : n_q * n_local].reshape(-1, n_q, n_local)
        sims = torch.cat([torch.einsum("qd,dqm->qm", q, c_local), q @ c[:, n_q * n_local:]],
                         dim=1)
        n_pos = pos_off.shape[0]
        labels = torch.zeros_like(sims)
        labels[:, :n_pos] = 1.0
        weights = torch.cat([inside[: n_q * n_local].reshape(n_q, n_local).float(),
                             inside[None, n_q * n_local:].float().expand(n_q, -1)], dim=1)
        own = pick[None, :] == torch.arange(n_q, device=device)[:, None]
        weights[:, n_local:][own] = 0.0  # a query's own correspondence is a positive
        ap = quantized_ap(sims, labels, weights, n_bins)
        has_pos = (labels * weights).sum(dim=1) > 0
        losses.append(1.0 - ap[has_pos])
    if not losses:
        return d1.sum() * 0.0
    return torch.cat(losses).mean()


def _window_softargmax(s: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
                       radius: int, temperature: float) -> torch.Tensor:
    """Eq. 2 on (H, W) ``s`` around integer (N,) peaks (≥ ``radius`` from the border) →
    (N, 2) subpixel (x, y), pixel centres at integers. The torch twin of
    ``models.keypoints.softargmax_offsets`` (which inference runs in numpy, without torch)."""
    offs = torch.arange(-radius, radius + 1, device=s.device)
    dy, dx = torch.meshgrid(offs, offs, indexing="ij")
    win = s[rows[:, None, None] + dy, cols[:, None, None] + dx].reshape(rows.shape[0], -1)
    w = torch.softmax(win / temperature, dim=1)
    ox = (w * dx.reshape(1, -1).to(s.dtype)).sum(dim=1)
    oy = (w * dy.reshape(1, -1).to(s.dtype)).sum(dim=1)
    return torch.stack([cols.to(s.dtype) + ox, rows.to(s.dtype) + oy], dim=1)


def _carried_keypoints(s: torch.Tensor, cand: torch.Tensor, corr: torch.Tensor, radius: int,
                       temperature: float, max_points: int) -> torch.Tensor | None:
    """The ``max_points`` best candidate peaks of (H, W) ``s`` (bool (H, W) ``cand``), eq. 2
    softargmax-refined, carried into I' through (H, W, 2) ``corr``: (N, 2) x, y with the
    gradient of the softargmax; None without candidates."""
    rows, cols = torch.nonzero(cand, as_tuple=True)
    if rows.numel() == 0:
        return None
    height, width = s.shape
    top = torch.argsort(s[rows, cols].detach(), descending=True)[:max_points]
    p1 = _window_softargmax(s, rows[top], cols[top], radius, temperature)
    grid = to_grid(p1, height, width)[None, None]
    return F.grid_sample(corr.permute(2, 0, 1)[None], grid, mode="bilinear",
                         align_corners=True)[0, :, 0].T


def reprojection_loss(s1: torch.Tensor, s2: torch.Tensor, corr: torch.Tensor,
                      valid: torch.Tensor, radius: int = _INFERENCE.nms_radius,
                      temperature: float = _INFERENCE.temperature, max_points: int = 128,
                      border: int = _INFERENCE.border_px) -> torch.Tensor:
    """Mean distance (px) between a keypoint of I carried to I' and the softargmax of S'
    there (see module docstring). s1, s2 (B, 1, H, W); corr (B, H, W, 2); valid (B, H, W)."""
    batch, _, height, width = s1.shape
    size = 2 * radius + 1
    with torch.no_grad():
        peak = s1 == F.max_pool2d(s1, size, stride=1, padding=radius)
        ok = F.max_pool2d((~valid[:, None]).float(), size, stride=1, padding=radius) == 0
        cand = (peak & ok)[:, 0]
        b = max(border, radius)
        cand[:, :b], cand[:, -b:], cand[:, :, :b], cand[:, :, -b:] = False, False, False, False
    errors = []
    lo, hi_x, hi_y = radius, width - 1 - radius, height - 1 - radius
    for k in range(batch):
        q = _carried_keypoints(s1[k, 0], cand[k], corr[k], radius, temperature, max_points)
        if q is None:
            continue
        centre = q.detach().round().long()
        inside = ((centre[:, 0] >= lo) & (centre[:, 0] <= hi_x)
                  & (centre[:, 1] >= lo) & (centre[:, 1] <= hi_y))
        if not bool(inside.any()):
            continue
        p2 = _window_softargmax(s2[k, 0], centre[inside, 1], centre[inside, 0], radius,
                                temperature)
        # Charbonnier distance: smooth at 0, where the plain norm's gradient is undefined
        errors.append(torch.sqrt(((p2 - q[inside]) ** 2).sum(dim=1) + 1e-4))
    if not errors:
        return s1.sum() * 0.0
    return torch.cat(errors).mean()


def _peak_mask(s: torch.Tensor, radius: int, border: int) -> torch.Tensor:
    """(B, H, W) NMS peaks of (B, 1, H, W) ``s`` above 0 (ties kept, as
    ``models.keypoints`` with its default threshold), none within ``border`` px of the edge."""
    peak = ((s == F.max_pool2d(s, 2 * radius + 1, stride=1, padding=radius)) & (s > 0))[:, 0]
    b = max(border, radius)
    peak[:, :b], peak[:, -b:], peak[:, :, :b], peak[:, :, -b:] = False, False, False, False
    return peak


def _nearest_peaks(peaks: torch.Tensor, q: torch.Tensor, radius: int,
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For (N, 2) points ``q`` (x, y) at least 2·radius from the border of the (H, W) mask:
    integer (rows, cols) of the nearest peak within the (2r+1)² window around each rounded
    point, and the (N,) bool of points that have one."""
    offs = torch.arange(-radius, radius + 1, device=q.device)
    oy, ox = (o.reshape(1, -1) for o in torch.meshgrid(offs, offs, indexing="ij"))
    centre = q.round().long()
    wy, wx = centre[:, 1:2] + oy, centre[:, 0:1] + ox
    dist = (wx - q[:, 0:1]) ** 2 + (wy - q[:, 1:2]) ** 2
    found = peaks[wy, wx]
    best = torch.where(found, dist, torch.full_like(dist, float("inf"))).argmin(dim=1)
    pick = torch.arange(q.shape[0], device=q.device)
    return wy[pick, best], wx[pick, best], found.any(dim=1)


def peak_reprojection_loss(s1: torch.Tensor, s2: torch.Tensor, corr: torch.Tensor,
                           valid: torch.Tensor, radius: int = _INFERENCE.nms_radius,
                           temperature: float = _INFERENCE.temperature, max_points: int = 128,
                           border: int = _INFERENCE.border_px,
                           ) -> tuple[torch.Tensor, float]:
    """Mean distance (px) between a keypoint of I carried to I' and the nearest keypoint
    detected in I' (see module docstring), and the fraction of carried points with no
    detection within ``radius``. s1, s2 (B, 1, H, W); corr (B, H, W, 2); valid (B, H, W)."""
    batch, _, height, width = s1.shape
    with torch.no_grad():
        ok = F.max_pool2d((~valid[:, None]).float(), 2 * radius + 1, stride=1,
                          padding=radius)[:, 0] == 0
        cand = _peak_mask(s1, radius, border) & ok
        peaks2 = _peak_mask(s2, radius, border)
    errors, missed, carried = [], 0, 0
    lo, hi_x, hi_y = 2 * radius, width - 1 - 2 * radius, height - 1 - 2 * radius
    for k in range(batch):
        q = _carried_keypoints(s1[k, 0], cand[k], corr[k], radius, temperature, max_points)
        if q is None:
            continue
        qd = q.detach()
        inside = ((qd[:, 0] >= lo) & (qd[:, 0] <= hi_x) & (qd[:, 1] >= lo)
                  & (qd[:, 1] <= hi_y))
        if not bool(inside.any()):
            continue
        r2, c2, found = _nearest_peaks(peaks2[k], qd[inside], radius)
        carried += int(found.numel())
        missed += int((~found).sum())
        if not bool(found.any()):
            continue
        p2 = _window_softargmax(s2[k, 0], r2[found], c2[found], radius, temperature)
        errors.append(torch.sqrt(((p2 - q[inside][found]) ** 2).sum(dim=1) + 1e-4))
    miss = missed / carried if carried else 0.0
    if not errors:
        return s1.sum() * 0.0, miss
    return torch.cat(errors).mean(), miss
