"""The boundary points of a sampled template, for bounds from pairs of them.

Every spec is |exp(harmonic function)| of log L, so over a template region its
extremes lie on the region's boundary (maximum principle); the tracking pairs of
``bounds(pairs="boundary")`` are taken over these points only, O(m²) for m
boundary points instead of O(n²). The boundary is found in Nichols coordinates by
an alpha shape, so concave templates keep their concave edges.

Takes: template points at one frequency (complex, relative or absolute).
Returns: the sorted indices of the points on (or near) the boundary.

References
----------
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT). QFT Publications.
"""

from __future__ import annotations

import numpy as np

__all__ = ["template_boundary"]


def template_boundary(rel: np.ndarray, *, alpha: float = 2.5) -> np.ndarray:
    """Indices of template points on (or near) the template's boundary.

    Every spec is |exp(harmonic function)| of log L, so over a template region
    its extremes lie on the region's boundary (maximum principle), as long as
    the region holds no plant with L_i = −1 (there |T| is unbounded inside).
    For a sampled template that is an approximation: an interior sample can be
    nearer the critical point than every boundary sample, so bounds from the
    boundary points alone (``bounds(pairs="boundary")``) can miss a little.

    The boundary of the sampled template is taken from a Delaunay triangulation
    in Nichols coordinates (phase, log-magnitude, each scaled to the
    template's extent) with triangles whose longest edge
    exceeds ``alpha`` × the median edge removed (an alpha shape), so concave
    templates keep their concave edges.

    Parameters
    ----------
    rel : ndarray of complex, shape (n,)
        Template points (relative or absolute).

    Returns
    -------
    ndarray of int, sorted indices into ``rel``.
    """
    from scipy.spatial import Delaunay, QhullError

    n = rel.size
    if n <= 8:
        return np.arange(n)
    x = np.unwrap(np.angle(rel))
    x = x - np.median(x)
    x = np.angle(np.exp(1j * x))
    y = np.log(np.abs(rel))
    pts = np.column_stack([x, y])
    span = np.ptp(pts, axis=0)
    if np.any(span < 1e-12):
        return np.arange(n)
    pts = pts / span
    uniq, inverse = np.unique(np.round(pts, 12), axis=0, return_inverse=True)
    if uniq.shape[0] <= 8:
        return np.arange(n)
    try:
        tri = Delaunay(uniq)
    except QhullError:
        return np.arange(n)
    simp = tri.simplices
    edges = np.stack([simp[:, [0, 1]], simp[:, [1, 2]], simp[:, [2, 0]]], axis=1)
    lengths = np.linalg.norm(uniq[edges[..., 0]] - uniq[edges[..., 1]], axis=-1)
    keep = lengths.max(axis=1) <= alpha * np.median(lengths)
    kept = edges[keep].reshape(-1, 2)
    kept = np.sort(kept, axis=1)
    # an edge on one kept triangle only is a boundary edge (each edge as one integer:
    # np.unique over rows sorts a structured view, 40 times slower)
    code, counts = np.unique(kept[:, 0] * uniq.shape[0] + kept[:, 1], return_counts=True)
    once = code[counts == 1]
    boundary_unique = np.unique(np.concatenate([once // uniq.shape[0], once % uniq.shape[0]]))
    # vertices not in any kept triangle are isolated: keep them too
    in_kept = np.zeros(uniq.shape[0], dtype=bool)
    in_kept[simp[keep].ravel()] = True
    mask_u = np.zeros(uniq.shape[0], dtype=bool)
    mask_u[boundary_unique] = True
    mask_u |= ~in_kept
    return np.flatnonzero(mask_u[inverse.reshape(-1)])
