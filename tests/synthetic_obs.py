"""Synthetic tube-centre observations with known truth (shared by the uncertainty and
calibration tests; no images involved). Coordinates: frame mm in, LPS mm out."""

from __future__ import annotations

import numpy as np

from zframe.geometry import FrameModel
from zframe.solving import Observations
from zframe.transform import RigidTransform


def crossing_observations(frame: FrameModel, pose: RigidTransform, z_planes_lps, noise_mm=0.0,
                          rng=None, tube_bias_mm=None, cov=True) -> Observations:
    """Where the posed tubes of ``frame`` cross axial planes at ``z_planes_lps`` (LPS mm),
    plus independent in-plane noise (SD ``noise_mm`` per axis: a float, or a dict by tube
    kind) and an optional per-tube bias ``tube_bias_mm`` ((n_tubes, 2) mm in (x, y) LPS,
    the same in every slice)."""
    rng = np.random.default_rng(0) if rng is None else rng
    u, v, _ = np.eye(3)
    rows = []
    for k, z in enumerate(z_planes_lps):
        for t, tube in enumerate(frame.tubes):
            p = pose.apply(frame.starts[t])
            d = pose.apply_vector(frame.directions[t])
            x = p + d * ((z - p[2]) / d[2])
            sd = noise_mm[tube.kind] if isinstance(noise_mm, dict) else noise_mm
            x = x + sd * (rng.normal() * u + rng.normal() * v)
            if tube_bias_mm is not None:
                x = x + tube_bias_mm[t][0] * u + tube_bias_mm[t][1] * v
            rows.append((k, t, x, [0.0, 0.0, z]))
    m = len(rows)
    return Observations(
        np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
        np.array([r[2] for r in rows], float), np.array([r[3] for r in rows], float),
        np.tile(u, (m, 1)), np.tile(v, (m, 1)),
        np.tile(np.eye(2), (m, 1, 1)) if cov else None,
    )
