"""Make docs/phantom_slices.png (the 7 slices of the default ``paper`` phantom) and
docs/clinical_phantom.png (eight of the 20 slices of a ``clinical`` phantom).

Run from the repository root::

    python docs/make_phantom_figure.py [--seed N] [--out PATH]        # paper
    python docs/make_phantom_figure.py --clinical [--seed N] [--out PATH]
    python docs/make_phantom_figure.py --z003-real [--seed N] [--out PATH]

The last sets slices of the shared real z003 scan (``../shared/data/real/``, when
present) above the same slices of a ``z003-real`` phantom (docs/z003_real_phantom.png).

Crosses mark the truth crossings (tube axis through each slice's centre plane); in the
clinical figure green + marks a crossing truth.json calls visible, orange x one it does
not (air, tube end, cut by the image edge or below the contrast-to-noise limit).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless
import matplotlib.pyplot as plt
import numpy as np

from zframe.phantom import load_scenario, render


def _phantom(scenario: str, seed: int):
    """The rendered phantom, its voxels, truth crossings (pixels), slice count and
    pixel spacing."""
    ph = render(load_scenario(scenario), seed)
    _, rc = ph.crossings()
    return ph, ph.volume.voxels, rc, ph.volume.n_slices, ph.volume.pixel_spacing_mm


def make_figure(seed: int, out: Path, scenario: str = "paper") -> Path:
    ph, vox, rc, n, (sr, sc) = _phantom(scenario, seed)
    vmax = float(np.percentile(vox, 99.9))
    ncol = 4
    nrow = -(-(n + 1) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.0 * ncol, 3.15 * nrow), constrained_layout=True)
    axes = axes.ravel()
    pos = ph.volume.slice_positions_mm
    for k in range(n):
        ax = axes[k]
        ax.imshow(vox[k], cmap="gray", vmin=0, vmax=vmax, interpolation="nearest", aspect=sr / sc)
        ok = np.isfinite(rc[k, :, 0])
        ax.plot(rc[k, ok, 1], rc[k, ok, 0], "+", color="tab:red", ms=6, mew=0.8)
        ax.set_title(f"slice {k + 1}: {pos[k]:+.1f} mm along normal", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    # Zoom on one diagonal tube in the middle slice: partial volume, blur and noise.
    k = n // 2
    diag = [
        i for i, t in enumerate(ph.frame.tubes) if not t.is_parallel and np.isfinite(rc[k, i, 0])
    ]
    ax = axes[n]
    if diag:
        i = diag[0]
        r, c = np.round(rc[k, i]).astype(int)
        h = 16
        r0, c0 = max(r - h, 0), max(c - h, 0)
        ax.imshow(
            vox[k, r0 : r + h + 1, c0 : c + h + 1],
            cmap="gray",
            vmin=0,
            vmax=vmax,
            interpolation="nearest",
            aspect=sr / sc,
        )
        ax.plot(rc[k, i, 1] - c0, rc[k, i, 0] - r0, "+", color="tab:red", ms=12, mew=1.2)
        ax.set_title(
            f"slice {k + 1}, tube {ph.frame.tubes[i].name} (zoom, 1 square = 1 pixel)", fontsize=8
        )
    for ax in axes[n:]:
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[n + 1 :]:
        ax.axis("off")
    p = ph.truth["pose"]
    fig.suptitle(
        f"zframe phantom '{scenario}', seed {seed}: {vox.shape[1]}x{vox.shape[2]}, "
        f"{sr:g} mm pixels, {ph.volume.slice_thickness_mm:g} mm slices; "
        f"tilt {p['tilt_deg']:.1f} deg, "
        f"in-plane {p['inplane_rotation_deg']:.1f} deg, SNR {ph.scenario.snr:g}.  "
        "Red + = truth crossing",
        fontsize=9,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def make_clinical_figure(seed: int, out: Path, scenario: str = "clinical") -> Path:
    ph, vox, rc, n, (sr, sc) = _phantom(scenario, seed)
    vmax = float(np.percentile(vox, 99.8))
    picks = sorted({round(x) for x in np.linspace(0, n - 1, 8)})
    fig, axes = plt.subplots(2, 4, figsize=(13.0, 7.0), constrained_layout=True)
    for ax, k in zip(axes.ravel(), picks):
        row = ph.truth["crossings"][k]
        ax.imshow(vox[k], cmap="gray", vmin=0, vmax=vmax, interpolation="nearest", aspect=sr / sc)
        vis = np.array([t["visible"] for t in row["tubes"]])
        ok = np.isfinite(rc[k, :, 0])
        ax.plot(rc[k, ok & vis, 1], rc[k, ok & vis, 0], "+", color="lime", ms=7, mew=0.9)
        ax.plot(rc[k, ok & ~vis, 1], rc[k, ok & ~vis, 0], "x", color="orange", ms=6, mew=0.9)
        snr = [t["snr"] for t in row["tubes"] if t["snr"] is not None]
        snr_txt = f", tube SNR {min(snr):.0f}-{max(snr):.0f}" if snr else ""
        ax.set_title(f"slice {k}: {len(row['visible'])} visible{snr_txt}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    counts = [len(r["visible"]) for r in ph.truth["crossings"]]
    p = ph.truth["pose"]
    n_tubes = len(ph.frame.tubes)
    return _finish(
        fig, out,
        f"zframe phantom '{scenario}', seed {seed}: {n} slices {vox.shape[1]}x{vox.shape[2]}, "
        f"{sr:g} mm pixels, {ph.volume.slice_thickness_mm:g} mm; tilt {p['tilt_deg']:.1f} deg; "
        f"all {n_tubes} tubes visible on {counts.count(n_tubes)} of {n} slices, >= 5 on "
        f"{sum(c >= 5 for c in counts)}.  green + visible, orange x not (truth.json)",
    )


def _finish(fig, out: Path, title: str) -> Path:
    fig.suptitle(title, fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=75)
    plt.close(fig)
    return out


REAL_Z003 = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / (
    "BRP2021_2_AX_TSE_T2_COVER_TEMPLATE_z003.nrrd"
)


def make_z003_figure(seed: int, out: Path, scenario: str = "z003-real") -> Path:
    from zframe import io

    ph, vox, rc, n, (sr, sc) = _phantom(scenario, seed)
    picks = [2, 4, 7, 10, 13, 16]
    rows = [(f"phantom {scenario} seed {seed}", vox, ph)]
    if REAL_Z003.is_file():
        rows.insert(0, ("real z003 scan", io.load(REAL_Z003).voxels, None))
    fig, axes = plt.subplots(len(rows), len(picks), figsize=(2.6 * len(picks), 2.8 * len(rows)),
                             constrained_layout=True, squeeze=False)
    for (label, v, p), line in zip(rows, axes):
        vmax = float(np.percentile(v, 99.9))
        for ax, k in zip(line, picks):
            ax.imshow(v[k], cmap="gray", vmin=0, vmax=vmax, interpolation="nearest", aspect=sr / sc)
            extra = "" if p is None else f", {len(p.truth['crossings'][k]['visible'])} visible"
            ax.set_title(f"{'real' if p is None else 'phantom'}: slice {k}{extra}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    return _finish(
        fig, out,
        f"z003 (nine tubes): {' above, '.join(r[0] for r in rows)}; {n} slices of "
        f"{ph.volume.slice_thickness_mm:g} mm, {vox.shape[1]}x{vox.shape[2]} at {sr:g} mm",
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenario", default=None, help="default: paper (clinical with --clinical)")
    ap.add_argument("--clinical", action="store_true", help="the clinical figure")
    ap.add_argument("--z003-real", action="store_true", help="real z003 scan beside its phantom")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    here = Path(__file__).parent
    if args.z003_real:
        make_z003_figure(args.seed, args.out or here / "z003_real_phantom.png",
                         args.scenario or "z003-real")
    elif args.clinical:
        make_clinical_figure(args.seed, args.out or here / "clinical_phantom.png",
                             args.scenario or "clinical")
    else:
        make_figure(args.seed, args.out or here / "phantom_slices.png", args.scenario or "paper")


if __name__ == "__main__":
    main()
