"""The ``zframe`` command line: ``zframe localize``, ``zframe phantom``, ``zframe bench``,
``zframe demo``.

Exit codes: 0 success; 1 input read but no valid pose found; 2 unusable input or
arguments. Every error is one clear message on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys

from .errors import InputError

__all__ = ["main"]

EXIT_OK, EXIT_NO_POSE, EXIT_BAD_INPUT = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    # argparse exits with 2 on bad arguments already; keep its message format.
    pass


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="zframe", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for register in _SUBCOMMANDS:
        register(sub)
    return parser


# ----------------------------------------------------------------- zframe phantom
def _add_phantom_parser(sub) -> None:
    p = sub.add_parser(
        "phantom",
        help="write a synthetic Z-frame MR phantom (DICOM series + truth.json)",
        description="Render a synthetic Z-frame MR phantom with a known pose and write "
        "OUT_DIR/dicom/*.dcm, OUT_DIR/truth.json and optionally OUT_DIR/volume.nii.gz.",
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="output folder (must be empty unless --force)")
    p.add_argument("--scenario", default="paper", help="shipped scenario name or JSON file (default: paper)")
    p.add_argument("--seed", type=int, default=0, help="random seed (pose, shading, noise); default 0")
    p.add_argument("--snr", type=float, help="signal / noise sigma")
    p.add_argument("--no-noise", action="store_true", help="no noise (overrides --snr)")
    p.add_argument("--tilt-deg", type=float, help="maximum random frame tilt, degrees")
    p.add_argument("--slices", type=int, help="number of slices")
    p.add_argument("--thickness", type=float, help="slice thickness, mm")
    p.add_argument("--gap", type=float, help="gap between slices, mm")
    p.add_argument("--pixel", type=float, help="square pixel spacing, mm")
    p.add_argument("--rows", type=int, help="image rows")
    p.add_argument("--cols", type=int, help="image columns")
    p.add_argument("--frame", help="frame model name or JSON file")
    p.add_argument("--orientation", choices=["axial", "coronal", "sagittal"], help="slice orientation")
    p.add_argument("--psf", type=float, help="in-plane PSF FWHM, mm (0 = none)")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=JSON",
        help="any scenario key, value in JSON, e.g. --set 'oblique_deg=[10,0,0]' (repeatable)",
    )
    p.add_argument("--nifti", action="store_true", help="also write OUT_DIR/volume.nii.gz")
    p.add_argument("--force", action="store_true", help="replace the phantom files in a non-empty OUT_DIR")
    p.set_defaults(func=_run_phantom)


def _run_phantom(args) -> int:
    from . import phantom

    flags = {
        "snr": args.snr, "max_tilt_deg": args.tilt_deg, "n_slices": args.slices,
        "slice_thickness_mm": args.thickness, "slice_gap_mm": args.gap, "rows": args.rows,
        "cols": args.cols, "frame": args.frame, "orientation": args.orientation,
        "psf_fwhm_mm": args.psf,
        "pixel_spacing_mm": None if args.pixel is None else [args.pixel, args.pixel],
    }
    overrides = dict(phantom.parse_assignment(a) for a in args.set)
    overrides.update({k: v for k, v in flags.items() if v is not None})
    if args.no_noise:
        overrides["snr"] = None
    ph, paths = phantom.generate(
        args.out_dir, args.scenario, args.seed, nifti=args.nifti, force=args.force, **overrides
    )
    logging.getLogger("zframe.cli").info(
        "phantom %s seed %d: %d slices -> %s", ph.scenario.name, ph.seed, ph.volume.n_slices, args.out_dir
    )
    return EXIT_OK


# Each entry adds one subcommand parser and sets ``func`` (args -> exit code) on it.
# --- subcommands: begin ---
_SUBCOMMANDS: list = [
    _add_phantom_parser,
]
# --- subcommands: end ---


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="zframe: %(levelname)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except InputError as exc:
        print(f"zframe: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("zframe: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
