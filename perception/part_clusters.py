"""Clusters of parts on the tray: which parts touch, and the k-means partition Algorithm 1 samples.

Parts are *touching* when the gap between their covering circles is too small for a fingertip
(`touch_gap_m`, by default one finger thickness plus 1 mm). k is the number of connected
components of that touching graph (a data-driven count of the clusters a human would see) and
k-means (scikit-learn, `n_init=1`) starts from the components' centroids, so it refines rather
than invents the partition. A k chosen by silhouette score instead splits touching blobs into
sub-clusters, which a push does not separate any better.
"""

from __future__ import annotations

import numpy as np

from perception.push_geometry import GripperGeom


def touching_components(centres_xy_m: np.ndarray, radii_m: np.ndarray, touch_gap_m: float) -> np.ndarray:
    """Component label per part of the graph "gap between covering circles < touch_gap_m"."""
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    n = len(pts)
    dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    adj = dist - radii[:, None] - radii[None, :] < touch_gap_m
    labels = np.full(n, -1)
    k = 0
    for s in range(n):
        if labels[s] >= 0:
            continue
        stack = [s]
        labels[s] = k
        while stack:
            i = stack.pop()
            for j in np.flatnonzero(adj[i] & (labels < 0)):
                labels[j] = k
                stack.append(int(j))
        k += 1
    return labels


def touch_gap(gripper_geom: GripperGeom, touch_gap_m: float | None) -> float:
    return gripper_geom.finger_thickness_m + 0.001 if touch_gap_m is None else touch_gap_m


def cluster_parts(
    centres_xy_m: np.ndarray, radii_m: np.ndarray, gripper_geom: GripperGeom, touch_gap_m: float | None = None
) -> np.ndarray:
    """k-means labels over the part centres; k = number of touching components (module doc)."""
    from sklearn.cluster import KMeans

    pts = np.asarray(centres_xy_m, dtype=float)
    gap = touch_gap(gripper_geom, touch_gap_m)
    components = touching_components(pts, radii_m, gap)
    k = int(components.max()) + 1
    if k == len(pts) or k == 1:
        return components
    init = np.array([pts[components == c].mean(axis=0) for c in range(k)])
    km = KMeans(n_clusters=k, init=init, n_init=1, random_state=0).fit(pts)
    return km.labels_.astype(int)
