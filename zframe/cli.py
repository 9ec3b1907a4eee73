"""The zframe command line: localize, demo, phantom, bench, calibrate, and the scanner
node's listen / watch.

Exit codes: 0 success; 1 the input was read but no valid pose was found; 2 unusable
input or arguments. Every error is one clear message on stderr: exit 2 prints
"zframe: error: ..."; exit 1 prints the full summary on stdout and the one line
"zframe: FAILED: reason" on stderr. With -v (anywhere on the command line) an unexpected
error also shows its traceback.

Building the parser imports nothing heavy: ``zframe --help`` loads argparse and this
module only, and each command imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import textwrap
import time

from .choices import CENTRE_METHODS, DIRECTIONS, SOLVE_METHODS  # no heavy import: --help stays fast
from .errors import InputError, LocalizationError

__all__ = ["main", "check_output_name", "resolve_network_target"]

_log = logging.getLogger("zframe")

EXIT_OK, EXIT_NO_POSE, EXIT_BAD_INPUT = 0, 1, 2

_METHOD_HELP = (
    "pose solver: multi-slice = one least-squares fit of every centre in its own slice plane "
    "(maximum likelihood; recommended); line-fit = the seed paper's method, a 3D line per tube "
    "through its centres, then the pose mapping the model's lines onto them; single-image = the "
    "classic closed form per slice, averaged over slices"
)
_CENTRE_HELP = ("blob centre: flip = the paper's flipping method (repairs sections damaged by bubbles "
                "or partial filling); centroid = intensity centroid")


def _shipped(kind: str) -> list[str]:
    """Names of the shipped frame models (``kind="frames"``) or scenarios, read from the
    package data folder without importing the modules that load them."""
    here = os.path.dirname(__file__)
    # a wheel install holds zframe/_phantoms; a source checkout (editable install, PYTHONPATH)
    # has phantoms/ beside the package: both are read directly, without importlib.resources
    wheel = os.path.join(here, "_phantoms", kind)
    checkout = os.path.join(here, os.pardir, "phantoms", kind)
    in_checkout = os.path.isfile(os.path.join(here, os.pardir, "pyproject.toml"))
    for folder in (wheel, checkout) if in_checkout else (wheel,):
        if os.path.isdir(folder):
            return sorted(name[:-5] for name in os.listdir(folder) if name.endswith(".json"))
    from importlib import resources  # an editable install maps zframe._phantoms to phantoms/

    try:
        found = resources.files("zframe._phantoms").joinpath(kind)
        return sorted(p.name[:-5] for p in found.iterdir() if p.name.endswith(".json"))
    except (ModuleNotFoundError, FileNotFoundError, NotADirectoryError):  # pragma: no cover - broken install
        return []


def _frame_help(what: str = "frame model") -> str:
    return f"{what}: a shipped name ({', '.join(_shipped('frames'))}) or a JSON / template .txt file"


def _emit(text: str) -> None:
    """Print to stdout; a reader that left early (``| head``) does not change the outcome,
    and a file name that is not UTF-8 is shown escaped instead of crashing the print."""
    try:
        try:
            print(text, flush=True)
        except UnicodeEncodeError:
            from .io import printable

            enc = getattr(sys.stdout, "encoding", None) or "utf-8"
            print(printable(text).encode(enc, "backslashreplace").decode(enc), flush=True)
    except BrokenPipeError:
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass


def _error_line(text: str) -> None:
    """One message on stderr (escaped where the terminal cannot show it; the escaping
    helper is imported only then, so that an early error stays fast)."""
    try:
        try:
            text.encode("utf-8")
        except UnicodeEncodeError:
            from .io import printable

            text = printable(text)
        print(text, file=sys.stderr, flush=True)
    except (UnicodeEncodeError, BrokenPipeError, OSError):
        pass


def _wrote(path, what: str) -> None:
    """Say which file a command wrote (one line per file, on stdout)."""
    _emit(f"  wrote {path} ({what})")


class _HelpFormatter(argparse.HelpFormatter):
    """Plain help text: each paragraph wrapped on its own (a paragraph whose lines are all
    indented, such as a list of examples, is kept as it is), and every option's choices
    and default said in its help unless the help already says them."""

    def _fill_text(self, text, width, indent):
        out = []
        for para in textwrap.dedent(text).strip("\n").split("\n\n"):
            lines, run = [], []
            for line in para.splitlines() + [None]:
                if line is None or line.startswith("  "):
                    if run:  # a run of plain lines: one wrapped sentence
                        lines.append(textwrap.fill(" ".join(" ".join(run).split()), width,
                                                   initial_indent=indent, subsequent_indent=indent,
                                                   break_on_hyphens=False))
                        run = []
                    if line is not None:
                        lines.append(indent + line)  # indented: kept as it is (examples)
                else:
                    run.append(line)
            out.append("\n".join(lines))
        return "\n\n".join(out) + "\n"

    def _split_lines(self, text, width):
        # never break inside a hyphenated name (single-image, --z-toward)
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)

    def _get_help_string(self, action):
        text = action.help or ""
        if text == argparse.SUPPRESS or isinstance(action, argparse._SubParsersAction):
            return text
        hidden = action.metavar is not None and not str(action.metavar).startswith("{")
        if action.choices is not None and hidden and not all(str(c) in text for c in action.choices):
            text += f" (one of: {', '.join(str(c) for c in action.choices)})"
        default = action.default
        # A flag (store_true / store_false) has no value to default to: "(default: True)"
        # on --no-report would read as "reports off by default".
        shown = (default not in (None, False, argparse.SUPPRESS) and not (isinstance(default, list) and not default)
                 and action.nargs != 0)
        if shown and "default" not in text and (action.option_strings or action.nargs in ("?", "*")):
            text += " (default: %(default)s)"
        return text


class _Parser(argparse.ArgumentParser):
    """argparse with zframe's help format; exits with 2 on bad arguments (argparse's own)."""

    def __init__(self, *args, formatter_class=_HelpFormatter, **kwargs):
        super().__init__(*args, formatter_class=formatter_class, **kwargs)


_DESCRIPTION = """\
Find where an MRI-guided robot is from MR images of its Z-frame fiducial: the pose
(frame -> DICOM patient LPS, mm and degrees) with quality figures, or a clear reason
why not.
"""

_EPILOG = """\
examples:
  zframe demo                                  make a phantom scan with a known pose, localize it
  zframe localize SCAN_DIR/ --report qa.html   localize a DICOM folder, write a QA report
  zframe localize scan.nrrd --json pose.json   a NIfTI or NRRD file works the same way
  zframe COMMAND --help                        every option of one command

exit codes: 0 done (localized); 1 the images were read but no valid pose was found;
2 unusable input or arguments. -v / --verbose may stand anywhere on the command line.
"""


def _version() -> str:
    from . import __version__

    return f"zframe {__version__} (Python {sys.version.split()[0]})"


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="zframe", description=_DESCRIPTION, epilog=_EPILOG)
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="log progress to stderr; an unexpected error shows its traceback")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    sub.required = True
    for register in _SUBCOMMANDS:
        register(sub)
    # -v after the command too: the command's own parser knows it, and leaves the value
    # given before the command alone when it is absent (default SUPPRESS).
    for p in set(sub.choices.values()):
        if not any("--verbose" in a.option_strings for a in p._actions):
            p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                           help="log progress to stderr; an unexpected error shows its traceback")
    return parser


# ----------------------------------------------------------------- zframe phantom
def _add_phantom_parser(sub) -> None:
    p = sub.add_parser(
        "phantom",
        help="write a synthetic Z-frame MR phantom (DICOM series + truth.json)",
        description="Render a synthetic Z-frame MR phantom with a known pose and write "
        "OUT_DIR/dicom/IM*.dcm, OUT_DIR/truth.json (the pose and every tube crossing) and, with "
        "--nifti, OUT_DIR/volume.nii.gz. Flags override the scenario's settings.",
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="output folder (must be new or empty unless --force)")
    p.add_argument("--scenario", default="paper", metavar="NAME",
                   help=f"a shipped scenario ({', '.join(_shipped('scenarios'))}) or a JSON file")
    p.add_argument("--seed", type=int, default=0, help="random seed (pose, shading, noise)")
    p.add_argument("--snr", type=float, help="signal / noise sigma (default: the scenario's)")
    p.add_argument("--no-noise", action="store_true", help="no noise (overrides --snr)")
    p.add_argument("--tilt-deg", type=float, help="largest random frame tilt, degrees")
    p.add_argument("--slices", type=int, help="number of slices")
    p.add_argument("--thickness", type=float, help="slice thickness, mm")
    p.add_argument("--gap", type=float, help="gap between slices, mm")
    p.add_argument("--pixel", type=float, help="square pixel spacing, mm")
    p.add_argument("--rows", type=int, help="image rows")
    p.add_argument("--cols", type=int, help="image columns")
    p.add_argument("--frame", metavar="NAME", help=_frame_help() + " (default: the scenario's)")
    p.add_argument("--orientation", choices=["axial", "coronal", "sagittal"], help="slice orientation")
    p.add_argument("--psf", type=float, help="in-plane PSF FWHM, mm (0 = none)")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=JSON",
        help="any scenario key, value in JSON, e.g. --set 'oblique_deg=[10,0,0]' (repeatable)",
    )
    p.add_argument("--nifti", action="store_true", help="also write OUT_DIR/volume.nii.gz")
    p.add_argument("--force", action="store_true", help="replace the phantom files in a non-empty OUT_DIR")
    # issue 22: a moving frame, one image at a time (zframe.phantom.trajectory)
    p.add_argument("--trajectory", metavar="SPEC",
                   help="render a moving frame image by image: still, step, ramp, drift or a JSON phase list "
                   "(OUT_DIR/dicom/IM*.dcm in acquisition order, truth.json per image; --nifti: series.nii.gz)")
    p.add_argument("--order", choices=["sequential", "interleaved"], default="sequential",
                   help="with --trajectory: the order the slab's slices are scanned in, pass after pass")
    p.add_argument("--image-time-s", type=float, default=1.0, metavar="S",
                   help="with --trajectory: seconds between images (default 1)")
    p.set_defaults(func=_run_phantom)


def _run_phantom(args) -> int:
    check_out_folder(args.out_dir, "OUT_DIR")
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
    if args.trajectory:  # issue 22
        return _run_trajectory(args, overrides)
    ph, paths = phantom.generate(
        args.out_dir, args.scenario, args.seed, nifti=args.nifti, force=args.force, **overrides
    )
    _emit(f"zframe phantom: scenario {ph.scenario.name}, seed {ph.seed}, frame {ph.scenario.frame}: "
          f"{ph.volume.n_slices} slices of {ph.volume.shape[1]}x{ph.volume.shape[2]} pixels")
    dicom = list(paths["dicom"])
    if dicom:
        _wrote(dicom[0].parent, f"{len(dicom)} DICOM files, {dicom[0].name} ... {dicom[-1].name}")
    _wrote(paths["truth"], "the true pose and every tube crossing")
    if "nifti" in paths:
        _wrote(paths["nifti"], "the same volume as NIfTI")
    return EXIT_OK


def _run_trajectory(args, overrides) -> int:
    """``zframe phantom OUT --trajectory SPEC``: a moving-frame sequence (issue 22)."""
    from .phantom import writers
    from .phantom.trajectory import load_trajectory, render_trajectory, write_trajectory

    writers._check_out_dir(args.out_dir, args.force)  # before any rendering
    traj = load_trajectory(args.trajectory, order=args.order, image_time_s=args.image_time_s)
    tp = render_trajectory(args.scenario, traj, args.seed, **overrides)
    paths = write_trajectory(tp, args.out_dir, nifti=args.nifti, force=args.force)
    v = tp.images[0].volume
    _emit(f"zframe phantom: trajectory {traj.name} ({traj.order}, {traj.image_time_s:g} s per image), scenario "
          f"{tp.scenario.name}, seed {tp.seed}: {len(tp.images)} images of {v.shape[1]}x{v.shape[2]} pixels over "
          f"{tp.scenario.n_slices} slab positions")
    dicom = list(paths["dicom"])
    _wrote(dicom[0].parent, f"{len(dicom)} DICOM files in acquisition order, {dicom[0].name} ... {dicom[-1].name}")
    _wrote(paths["truth"], "the true pose of every image")
    if "nifti" in paths:
        _wrote(paths["nifti"], "the complete passes as a NIfTI time series")
    return EXIT_OK


# ----------------------------------------------------------------- zframe localize
def _add_localize_parser(sub) -> None:
    p = sub.add_parser(
        "localize",
        help="find the Z-frame pose (frame -> LPS) in a DICOM folder/file, NIfTI or NRRD",
        description="Localize the Z-frame in INPUT and print the pose (frame -> DICOM patient LPS, "
        "mm) with its quality figures and the files written. Exit 0: localized; 1: read but no valid "
        "pose; 2: unusable input or arguments.",
    )
    p.add_argument("input", metavar="INPUT",
                   help="DICOM folder (searched recursively) or file, .nii / .nii.gz, or .nrrd")
    p.add_argument("--frame", default="z001", metavar="NAME", help=_frame_help())
    p.add_argument("--method", default="multi-slice", choices=SOLVE_METHODS, help=_METHOD_HELP)
    p.add_argument("--centre", dest="centre_method", default="flip", choices=CENTRE_METHODS, help=_CENTRE_HELP)
    p.add_argument("--slices", metavar="START:END",
                   help="slices to search, 0-based, END exclusive, e.g. 1:6 (default: every slice; the "
                   "pose decides which are used)")
    p.add_argument("--z-toward", default="S", type=str.upper, choices=DIRECTIONS, metavar="{L,R,A,P,S,I}",
                   help="patient direction frame +z points toward: decides between the frame "
                   "and its 180-degree twin, and is refused when the frame's z axis is near perpendicular to it")
    p.add_argument("--x-toward", type=str.upper, choices=DIRECTIONS, metavar="{L,R,A,P,S,I}",
                   help="patient direction frame +x points toward: decides turns about the frame's z axis "
                   "that the images cannot (a tube empty or out of view)")
    p.add_argument("--near", metavar="POSE.json",
                   help="an earlier zframe result (--json) for the same mounted frame: among poses the "
                   "images cannot tell apart, keep the one within 30 deg of it")
    p.add_argument("--plain", action="store_true",
                   help="no outlier rejection around the solver (for comparisons; default: robust)")
    p.add_argument("--series", metavar="UID", help="SeriesInstanceUID, when the folder holds several series")
    p.add_argument("--nifti-transform", choices=["sform", "qform"],
                   help="which NIfTI transform places the image, when its sform and qform disagree "
                   "(default: refused then; they must agree within 0.1 mm / 0.1 deg)")
    p.add_argument("--json", metavar="OUT", help="write the result as JSON")
    p.add_argument("--tfm", metavar="OUT", help="write the pose as an ITK transform file (3D Slicer)")
    p.add_argument("--txt", metavar="OUT", help="write the 4x4 frame -> LPS matrix as text (with a # header)")
    p.add_argument("--report", metavar="OUT.html", help="write a visual QA report (self-contained HTML)")
    _add_sro_arguments(p)
    p.add_argument("--igtl", metavar="HOST:PORT", help="send frame_to_ras to an OpenIGTLink server")
    p.add_argument("--igtl-name", default="ZFrameToScanner", help="OpenIGTLink message name")
    p.add_argument("--force", action="store_true", help="replace existing output files")
    p.add_argument("--target", metavar="X,Y,Z", help="TRE target of the uncertainty, frame mm "
                   "(default 0,0,100: 100 mm along frame +z)")
    p.set_defaults(func=_run_localize)


_OUTPUT_FLAGS = ("json", "tfm", "txt", "report", "sro")


def _add_sro_arguments(p) -> None:
    """``localize --sro`` (issue 25): the pose as a DICOM Spatial Registration object."""
    p.add_argument("--sro", metavar="OUT.dcm",
                   help="write the pose as a DICOM Spatial Registration object (DICOM input with a "
                   "FrameOfReferenceUID only; its matrix maps scan LPS mm to Z-frame frame mm, the inverse of "
                   "--txt; see the README, In the PACS)")
    p.add_argument("--sro-frame-uid", metavar="UID",
                   help="Frame of Reference UID of the Z-frame in --sro (default: one derived from the frame "
                   "model's geometry, the same in every run)")


def _check_sro_arguments(args) -> None:
    """Refuse a bad ``--sro-frame-uid`` (or one without ``--sro``) before any work."""
    if getattr(args, "sro_frame_uid", None):
        if not getattr(args, "sro", None):
            raise InputError("--sro-frame-uid needs --sro OUT.dcm")
        from .spatial_registration import check_frame_uid

        args.sro_frame_uid = check_frame_uid(args.sro_frame_uid)


def _sro_series(args, volume):
    """The scan's DICOM references for ``--sro``, checked before anything is printed or
    written (InputError, exit 2, for NIfTI / NRRD input or a scan without a Frame of
    Reference); None without ``--sro``."""
    if not getattr(args, "sro", None):
        return None
    from .spatial_registration import series_reference

    try:
        return series_reference(volume)
    except InputError as exc:
        raise InputError(f"--sro {args.sro}: {exc}") from None


def _check_outputs(args, flags=_OUTPUT_FLAGS) -> None:
    """Refuse before any work when an output cannot be written (nothing is changed).

    An output is refused when its folder is missing, when it is a folder, when it
    exists and ``--force`` was not given, when two outputs name the same file, and,
    even with ``--force``, when it is one of the inputs or lies inside the input folder
    (after resolving symlinks; also the same file through a hard link): zframe never
    writes over what it reads.
    """
    from pathlib import Path

    inputs = _input_paths(args, flags)
    seen = {}
    for flag in flags:
        value = getattr(args, flag, None)
        if value is None:
            continue
        if not str(value).strip():
            raise InputError(f"--{flag}: an empty file name; give the file to write")
        path = Path(value)
        resolved = path.resolve()
        if resolved in seen:
            raise InputError(f"--{flag} {path}: the same file is given for --{seen[resolved]}")
        seen[resolved] = flag
        for what, inp in inputs:
            if inp.is_dir() and (resolved == inp or inp in resolved.parents):
                raise InputError(
                    f"--{flag} {path}: is inside the input folder {inp}; zframe never writes into its input "
                    "(not even with --force): write the outputs elsewhere"
                )
            if resolved == inp or (path.exists() and inp.exists() and _same_file(path, inp)):
                raise InputError(
                    f"--{flag} {path}: is the input {what} {inp}; zframe never writes over an input "
                    "(not even with --force): choose another output file"
                )
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"--{flag} {path}: folder {parent} does not exist; create it first")
        if path.is_dir():
            raise InputError(f"--{flag} {path}: is a folder, not a file")
        if path.exists() and not args.force:
            raise InputError(f"--{flag} {path}: already exists; use --force to replace it")


def _input_paths(args, flags=_OUTPUT_FLAGS) -> list:
    """(description, resolved path) of everything the command reads: INPUT (with an
    NRRD's detached data file) and every other argument naming an existing file
    (``--frame model.json``, a prior pose, ...)."""
    from pathlib import Path

    from . import io

    out = []
    if getattr(args, "input", None):
        out.extend(("file", p) for p in io.input_paths(args.input))
    for name, value in sorted(vars(args).items()):
        if name in flags or name in ("input", "command_line") or not isinstance(value, str) or not value:
            continue
        try:
            p = Path(value)
            if p.is_file():
                out.append((f"--{name.replace('_', '-')}", p.resolve()))
        except (OSError, ValueError):
            continue
    return out


def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _localize_kwargs(args) -> dict:
    """The arguments of :func:`zframe.localize` the command line asked for."""
    kwargs = {"frame": args.frame, "method": args.method, "centre_method": args.centre_method,
              "slices": args.slices, "z_toward": args.z_toward, "x_toward": args.x_toward, "near": args.near,
              "robust": not args.plain}
    if getattr(args, "target", None):
        kwargs["target_frame_mm"] = _parse_target(args.target)
    return kwargs


def _localize_any_series(args):
    """Load INPUT; with several series, localize each and keep the one showing a frame."""
    from . import io

    kwargs = _localize_kwargs(args)
    t0 = time.perf_counter()
    try:
        volume = io.load(args.input, series=args.series, nifti_transform=getattr(args, "nifti_transform", None))
        _log.info("load: %d slice(s) of %d x %d pixels (%.3g x %.3g mm, %.3g mm thick) from %s in %.3f s",
                  volume.n_slices, volume.shape[1], volume.shape[2], *volume.pixel_spacing_mm,
                  volume.slice_thickness_mm, io.printable(args.input), time.perf_counter() - t0)
    except io.MultipleSeriesError as multi:
        found = []
        for info in multi.series:
            try:
                vol = io.load(args.input, series=info.uid)
            except InputError:
                continue
            loc = _checked_localize(vol, kwargs)
            if loc.ok:
                found.append((info, vol, loc))
        if len(found) == 1:
            info, vol, loc = found[0]
            others = len(multi.series) - 1
            loc = loc.with_warning(f"{io.printable(args.input)}: picked series {info.uid} ({info.description!r}), the only one "
                                   f"of {len(multi.series)} in which the frame was found ({others} other(s) ignored)")
            return vol, loc
        if not found:
            listing = "\n".join(f"  {s}" for s in multi.series)
            raise InputError(f"{args.input}: the frame was not found in any of its {len(multi.series)} series:\n"
                             f"{listing}\nchoose one with --series UID to see why") from None
        listing = "\n".join(f"  {info}" for info, _, _ in found)
        raise InputError(f"{args.input}: the frame was found in {len(found)} series; choose one with "
                         f"--series UID:\n{listing}") from None
    return volume, _checked_localize(volume, kwargs)


def _checked_localize(volume, kwargs):
    from .localization import localize

    try:
        return localize(volume, **kwargs)
    except ValueError as exc:  # invalid argument values (slices, z-toward, frame file)
        raise InputError(str(exc)) from None


#: What each output option writes, and the file name endings that say so. A name with no
#: ending at all (``/dev/stdout``, a pipe) is accepted; any other ending is refused, so that
#: ``--report qa.pdf`` never leaves HTML in a file that claims to be a PDF.
OUTPUT_FORMATS = {
    "json": ("JSON", (".json",)),
    "tfm": ("an ITK text transform", (".tfm", ".txt")),
    "txt": ("a text 4x4 matrix", (".txt", ".dat")),
    "report": ("a self-contained HTML page", (".html", ".htm")),
    "sro": ("a DICOM Spatial Registration object", (".dcm", ".dicom")),
}


def check_output_name(flag: str, value, formats=OUTPUT_FORMATS) -> None:
    """Refuse an output name whose ending promises another format than the one written.

    >>> check_output_name("report", "qa.html")
    >>> check_output_name("report", "qa.pdf")
    Traceback (most recent call last):
    ...
    zframe.errors.InputError: --report qa.pdf: the QA report is written as a self-contained HTML page, not PDF; name it qa.html (a browser prints it to PDF)
    """
    what, endings = formats[flag]
    name = os.path.basename(str(value))
    suffix = os.path.splitext(name)[1].lower()
    if not suffix or suffix in endings:
        return
    stem = name[: -len(suffix)] or "out"
    extra = " (a browser prints it to PDF)" if flag == "report" and suffix == ".pdf" else ""
    kind = "the QA report" if flag == "report" else f"--{flag}"
    raise InputError(f"--{flag} {value}: {kind} is written as {what}, not {suffix[1:].upper()}; name it "
                     f"{stem}{endings[0]}{extra}")


def _check_output_names(args, existing: bool = True) -> None:
    """Every output's name against its format; ``existing=False`` leaves out the outputs
    that exist (checked later, after the check that they are no input, which says more)."""
    for flag in OUTPUT_FORMATS:
        value = getattr(args, flag, None)
        if value is not None and str(value).strip() and (existing or not os.path.lexists(value)):
            check_output_name(flag, value)


def check_out_folder(path, what: str) -> None:
    """An output folder argument must not name an existing file (a folder is a folder)."""
    if path is not None and os.path.isfile(path):
        raise InputError(f"{what} {path}: is a file, not a folder; give a new or empty folder")


def _check_input_exists(path) -> None:
    """The input must exist (checked before anything heavy is imported)."""
    try:
        there = os.path.lexists(path)
    except (OSError, ValueError, TypeError):
        there = False
    if not there:
        raise InputError(f"{path}: no such file or folder")


def _check_slices_text(text: str) -> None:
    """``--slices START:END``: the form and the order, before the volume is read (whether the
    range fits the volume is checked once it is read)."""
    parts = str(text).split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start = int(parts[0]) if parts[0].strip() else None
        end = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise InputError(f"--slices must look like START:END (0-based, END exclusive, e.g. 1:6), got {text!r}") \
            from None
    if (start is not None and start < 0) or (end is not None and end < 0):
        raise InputError(f"--slices {text}: slice indices start at 0 (negative numbers are not counted from the end)")
    if start is not None and end is not None and start >= end:
        if start > end:
            raise InputError(f"--slices {text}: the range is reversed (START must be below END, END exclusive); "
                             f"did you mean {end}:{start}?")
        raise InputError(f"--slices {text}: the range is empty (END is exclusive); e.g. {start}:{start + 1} is "
                         f"slice {start} alone")


def resolve_network_target(text: str, flag: str, timeout_s: float | None = None) -> tuple[str, int]:
    """:func:`zframe.igtl.resolve_network_target` (imported when a command needs it: the
    CLI answers argument errors before heavy imports)."""
    from .igtl import RESOLVE_TIMEOUT_S, resolve_network_target as resolve

    return resolve(text, flag, RESOLVE_TIMEOUT_S if timeout_s is None else timeout_s)



def _log_stages(loc) -> None:
    """With -v: one line per pipeline stage, its time and what it found."""
    if not _log.isEnabledFor(logging.INFO):
        return
    from .report import stage_lines

    for line in stage_lines(loc):
        _log.info("%s", line)


def _parse_target(text: str) -> tuple[float, float, float]:
    """``--target X,Y,Z`` (frame mm) -> three finite floats, or an InputError."""
    import math

    try:
        target = tuple(float(v) for v in text.split(","))
    except ValueError:
        target = ()
    if len(target) != 3 or not all(math.isfinite(v) for v in target):
        raise InputError(f"--target must be three numbers X,Y,Z (frame mm), got {text!r}")
    return target


def _run_localize(args) -> int:
    # Everything that can be judged without the pipeline is checked first, before the
    # heavy imports: a wrong path or option answers at once.
    _check_input_exists(args.input)
    _check_output_names(args, existing=False)
    if args.slices is not None:
        _check_slices_text(args.slices)
    if getattr(args, "target", None):
        _parse_target(args.target)
    igtl_target = None
    if args.igtl:
        igtl_target = resolve_network_target(args.igtl, "--igtl")
        from .igtl import check_device_name

        check_device_name(args.igtl_name)
    t0 = time.perf_counter()
    from . import io  # the readers only: a file that cannot be read is answered before the pipeline is imported

    _check_outputs(args)
    _check_output_names(args)
    _check_sro_arguments(args)
    _log.info("checked the arguments and outputs in %.3f s (imports included)", time.perf_counter() - t0)
    volume, loc = _localize_any_series(args)
    from . import report

    sro_series = _sro_series(args, volume)
    if not loc.ok:  # the likelier cause first: another shipped model that fits
        from .localization import suggest_frame

        loc = suggest_frame(volume, loc)
    source = io.printable(args.input)
    _log_stages(loc)
    _emit(report.summary_text(loc, source, style="cli"))
    # Every output is computed before the first is written, so a failure on the way
    # leaves no file claiming success; each file is then written atomically.
    outputs = []
    if args.json:
        outputs.append((args.json, report.result_json(loc, source, style="cli"), "result JSON"))
    if args.report:
        from .qa import html_report

        t0 = time.perf_counter()
        page = html_report(volume, loc, source=source, command=getattr(args, "command_line", None))
        _log.info("report: QA report drawn in %.3f s (%d kB)", time.perf_counter() - t0, len(page) // 1024)
        outputs.append((args.report, page, "QA report"))
    if loc.ok and args.txt:
        outputs.append((args.txt, report.pose_text(loc, source), "4x4 frame -> LPS matrix"))
    if loc.ok and args.tfm:
        from .transform import itk_tfm_text

        outputs.append((args.tfm, itk_tfm_text(loc.frame_to_ras), "ITK transform for 3D Slicer, to-parent frame -> RAS"))
    if loc.ok and sro_series is not None:
        from .spatial_registration import registration_bytes, registration_from_localization

        sro = registration_from_localization(volume, loc, args.sro_frame_uid, series=sro_series)
        outputs.append((args.sro, registration_bytes(sro), "DICOM Spatial Registration: scan LPS -> Z-frame frame"))
    if loc.ok and igtl_target is not None:
        from .igtl import send_transform

        send_transform(igtl_target[0], igtl_target[1], loc.frame_to_ras.matrix, name=args.igtl_name)
    for path, content, what in outputs:
        t0 = time.perf_counter()
        written = io.write_output(path, content, force=args.force)
        _log.info("write: %s (%d bytes) in %.3f s", written, len(content), time.perf_counter() - t0)
        _wrote(written, what)
    if not loc.ok:
        skipped = [f"--{flag}" for flag in ("txt", "tfm", "sro", "igtl") if getattr(args, flag, None)]
        if skipped:
            _emit(f"  not written: {', '.join(skipped)} (no pose passed its checks)")
        _error_line(f"zframe: FAILED: {_one_line(loc.verdict.describe('cli'))}")
        return EXIT_NO_POSE
    if igtl_target is not None:
        _emit(f"  sent {args.igtl_name} (frame_to_ras) to OpenIGTLink server {args.igtl}")
    return EXIT_OK


def _one_line(text) -> str:
    return " ".join(str(text or "no pose").split())


# ----------------------------------------------------------------- zframe demo
def _add_demo_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="built-in example: make a phantom scan with a known pose and localize it",
        description="Render the 'paper' phantom (7 axial slices, 0.5 mm pixels, 3 mm slices, SNR 20) as a "
        "DICOM series in OUT_DIR/dicom, localize the frame from those files, compare the pose with the "
        "truth, and write OUT_DIR/result.json and OUT_DIR/report.html.",
    )
    p.add_argument("out_dir", nargs="?", default="zframe-demo", metavar="OUT_DIR",
                   help="folder for the example files (must be new or empty unless --force)")
    p.add_argument("--seed", type=int, default=0, help="phantom seed")
    p.add_argument("--force", action="store_true", help="reuse a non-empty OUT_DIR")
    p.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    from pathlib import Path

    import numpy as np

    from . import io, phantom, report
    from .localization import localize
    from .qa import html_report
    from .transform import rotation_error_deg

    out = Path(args.out_dir)
    check_out_folder(out, "OUT_DIR")
    ph, paths = phantom.generate(out, "paper", args.seed, force=args.force)
    dicom_dir = out / "dicom"
    _emit(f"zframe demo: wrote a {ph.volume.n_slices}-slice phantom DICOM series to {dicom_dir}")
    volume = io.load(dicom_dir)
    loc = localize(volume)
    _log_stages(loc)
    _emit(report.summary_text(loc, str(dicom_dir), style="cli"))
    written = [(dicom_dir, f"{len(paths['dicom'])} DICOM files of the phantom"),
               (paths["truth"], "the phantom's true pose")]
    outputs = [(out / "result.json", report.result_json(loc, str(dicom_dir), style="cli"), "result JSON"),
               (out / "report.html", html_report(volume, loc, source=str(dicom_dir), command=args.command_line),
                "QA report")]
    for path, content, what in outputs:
        written.append((io.write_output(path, content, force=True), what))
    if loc.ok:
        truth = ph.frame_to_lps
        dt = float(np.linalg.norm(loc.pose.translation - truth.translation))
        dr = rotation_error_deg(loc.pose, truth)
        _emit(f"  versus the phantom's truth: translation error {dt:.4f} mm, rotation error {dr:.4f} deg")
    for path, what in written:
        _wrote(path, what)
    if not loc.ok:
        _error_line(f"zframe: FAILED: {_one_line(loc.verdict.describe('cli'))}")
        return EXIT_NO_POSE
    _emit(f"  next: open {out / 'report.html'}, or try: zframe localize {dicom_dir} --report qa.html")
    return EXIT_OK


# ------------------------------------------------------------------- zframe bench
def _add_bench_parser(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="accuracy benchmark: seeded simulation studies of the localization methods",
        description="Run seeded phantom studies (--list shows them and their groups) and write "
        "OUT/results.csv, OUT/report.md, OUT/report.html and the plots (PNG). The same --seed gives "
        "the same numbers for any --workers and --scheduler.",
    )
    p.add_argument("--scenario", default="paper", metavar="NAME",
                   help=f"a shipped scenario ({', '.join(_shipped('scenarios'))}) or a JSON file")
    p.add_argument("--study", default="methods",
                   help="study name, group (paper, sweeps, all, ...) or comma list; --list shows them")
    p.add_argument("--list", action="store_true", help="list the studies and groups, then exit")
    p.add_argument("--trials", type=int, default=20, help="trials per condition")
    p.add_argument("--seed", type=int, default=0, help="base seed")
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes, or the LocalCluster size with --scheduler local")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the trials on Dask: 'local' starts a LocalCluster of --workers processes, "
                   "tcp://HOST:PORT uses a running scheduler (needs pip install \"zframe[distributed]\")")
    p.add_argument("--target", metavar="X,Y,Z",
                   help="TRE target in frame coordinates, mm (default: --target-distance-mm along frame +z)")
    p.add_argument("--target-distance-mm", type=float, default=100.0,
                   help="TRE target distance from the frame centre along frame +z, mm")
    p.add_argument("--out", metavar="DIR", help="output folder (must be empty unless --force); required")
    p.add_argument("--force", action="store_true", help="overwrite the benchmark files in a non-empty DIR")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr (by default: a bar on a terminal, "
                   "else a line every few seconds with the trials done and the time left)")
    p.set_defaults(func=_run_bench)


def _run_bench(args) -> int:
    from . import bench

    if args.list:
        for s in bench.all_studies().values():
            _emit(f"{s.name:18s} {s.title} ({len(s.conditions)} condition(s), "
                  f"{len({v for c in s.conditions for v in c.variants})} variant(s))")
        for g, names in bench.study_groups().items():
            _emit(f"group {g}: {', '.join(names)}")
        return EXIT_OK
    if args.out is None:
        raise InputError("zframe bench needs --out DIR (or --list)")
    check_out_folder(args.out, "--out")
    target = None
    if args.target is not None:
        try:
            target = tuple(float(v) for v in args.target.split(","))
        except ValueError:
            target = ()
        if len(target) != 3:
            raise InputError(f"--target must be three numbers X,Y,Z (mm), got {args.target!r}")
    if args.scheduler and not args.verbose:
        # Dask logs every worker start and stop at INFO (its loggers get their levels when
        # distributed is imported); zframe's own messages say what matters.
        try:
            import distributed  # noqa: F401
        except ImportError:
            pass  # the executor says how to install it
        for name in [n for n in logging.root.manager.loggerDict if n.split(".")[0] == "distributed"]:
            logging.getLogger(name).setLevel(logging.ERROR)
    studies = tuple(s.name for s in bench.resolve_studies(args.study))
    config = bench.BenchConfig(
        scenario=args.scenario, studies=studies, trials=args.trials, seed=args.seed, workers=args.workers,
        target_frame=target, target_distance_mm=args.target_distance_mm, study_spec=args.study,
        scheduler=args.scheduler,
    )
    written = bench.run_benchmark(config, args.out, force=args.force,
                                  progress=not args.quiet)
    _emit(f"zframe bench: {', '.join(studies)} on scenario {args.scenario}, {args.trials} trial(s) per "
          f"condition, seed {args.seed}")
    for path in written.values():
        _emit(f"  wrote {path}")
    report = written.get("report.html") or written.get("report.md")
    if report is not None:
        _emit(f"  the report: {report}")
    return EXIT_OK


# ----------------------------------------------------------------- zframe calibrate (issue 11)
def _add_calibrate_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate the as-built frame (its tube axes) from scans of it; write a frame model JSON",
        description="Fit the physical frame's tube axes jointly with every scan's pose (bundle "
        "adjustment with a manufacturing-tolerance prior) and write a frame model usable with "
        "--frame, with a calibration block (sources and hashes, residuals, deviations). Exit 0: "
        "written; 2: unusable input (a scan that does not localize, too few slices, scans of "
        "different frames) or arguments.",
    )
    p.add_argument("scans", nargs="+", metavar="SCAN", help="scans of one physical frame (DICOM folder, "
                   "NIfTI, NRRD); several scans at different poses calibrate best")
    p.add_argument("--frame", default="z001", help="nominal frame model name or JSON file (default z001)")
    p.add_argument("--slices", metavar="START:END", help="slices to use in every scan (default: automatic)")
    p.add_argument("--z-toward", default="S", metavar="{L,R,A,P,S,I}",
                   help="patient direction frame +z points toward (default S)")
    p.add_argument("--name", help="name of the calibrated model (default NOMINAL-calibrated)")
    p.add_argument("--out", required=True, metavar="FRAME.json", help="calibrated frame model to write")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=_run_calibrate)


def _run_calibrate(args) -> int:
    from pathlib import Path

    from . import io
    from .calibration import calibrate, calibrated_frame_json

    out = Path(args.out)
    check_output_name("out", out, {"out": ("a frame model JSON", (".json",))})
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"--out {out}: folder {parent} does not exist; create it first")
    if out.exists() and not args.force:
        raise InputError(f"--out {out}: already exists; use --force to replace it")
    scans = [str(s) for s in args.scans]
    resolved = [Path(s).resolve() for s in scans]
    if len(set(resolved)) < len(resolved):
        raise InputError("the same scan is given twice; a calibration needs distinct scans")
    inputs = [p for s in scans for p in io.input_paths(s)]
    if Path(str(args.frame)).is_file():
        inputs.append(Path(str(args.frame)).resolve())
    target = out.resolve()
    for inp in inputs:
        if inp.is_dir() and (target == inp or inp in target.parents):
            raise InputError(f"--out {out}: is inside the input folder {inp}; zframe never writes into its input "
                             "(not even with --force): write the model elsewhere")
        if target == inp or (out.exists() and inp.exists() and _same_file(out, inp)):
            raise InputError(f"--out {out}: is the input {inp}; zframe never writes over an input (not even "
                             "with --force): choose another output file")
    volumes = [io.load(s) for s in scans]
    try:
        result = calibrate(volumes, frame=args.frame, slices=args.slices, z_toward=args.z_toward,
                           sources=scans, name=args.name)
    except ValueError as exc:  # InputError is a ValueError too: argument values, frame file
        raise InputError(str(exc)) from None
    io.write_output(out, calibrated_frame_json(result), force=args.force)
    _emit(_calibration_summary(result, out))
    return EXIT_OK


def _calibration_summary(result, out) -> str:
    b = [r["rms_mm"] for r in result.residuals_before]
    a = [r["rms_mm"] for r in result.residuals_after]
    mb = [r["median_mm"] for r in result.residuals_before]
    ma = [r["median_mm"] for r in result.residuals_after]
    lines = [f"zframe calibrate: {result.nominal.name} as built, from {len(result.poses)} scan(s) -> {out}",
             "  in-plane residuals (in-sample, inlier centres), per scan: RMS "
             + ", ".join(f"{x:.3f} -> {y:.3f}" for x, y in zip(b, a)) + " mm; median "
             + ", ".join(f"{x:.3f} -> {y:.3f}" for x, y in zip(mb, ma)) + " mm",
             "  tube deviations from nominal (offset of the midpoint, mm +- SE; tilt, deg +- SE):"]
    for d in result.deviations:
        axes = d.to_dict()["axes"]
        lines.append(
            f"    {d.name:>4} ({d.kind}): {axes[0]} {d.offset_mm[0]:+.3f} +- {d.offset_se_mm[0]:.3f}, "
            f"{axes[1]} {d.offset_mm[1]:+.3f} +- {d.offset_se_mm[1]:.3f}; tilt {d.tilt_deg[0]:+.2f} +- "
            f"{d.tilt_se_deg[0]:.2f}, {d.tilt_deg[1]:+.2f} +- {d.tilt_se_deg[1]:.2f} "
            f"[{', '.join(d.status)}]")
    lines.append("  fitted = determined by the scans; prior = kept near nominal by the manufacturing-tolerance "
                 "prior; fixed = nominal. Cross-validate: zframe localize OTHER_SCAN --frame " + str(out))
    return "\n".join(lines)


# ------------------------------------------------------- zframe listen / zframe watch
def _add_node_arguments(p) -> None:
    """Arguments ``listen`` and ``watch`` share: completion, localization, OpenIGTLink."""
    p.add_argument("--idle-s", type=float, default=5.0, metavar="S",
                   help="a series is complete when nothing of it arrived/changed for S seconds (default 5)")
    p.add_argument("--frame", default="z001", help="frame model name or JSON file (default z001)")
    p.add_argument("--method", default="multi-slice", choices=SOLVE_METHODS, help=_METHOD_HELP)
    p.add_argument("--centre", dest="centre_method", default="flip", choices=CENTRE_METHODS, help=_CENTRE_HELP)
    p.add_argument("--z-toward", default="S", metavar="{L,R,A,P,S,I}",
                   help="patient direction frame +z points toward (default S)")
    p.add_argument("--x-toward", metavar="{L,R,A,P,S,I}",
                   help="patient direction frame +x points toward: decides turns about the frame's z axis the "
                   "images cannot (a tube empty or out of view); default: none (such a series fails)")
    p.add_argument("--series-filter", metavar="REGEX",
                   help="localize only series whose SeriesDescription matches REGEX (Python re.search)")
    p.add_argument("--igtl", metavar="HOST:PORT", help="send each pose (frame_to_ras) to this OpenIGTLink server")
    p.add_argument("--igtl-name", default="ZFrameToScanner", help="OpenIGTLink message name")
    p.add_argument("--igtl-ack", nargs="?", type=float, const=5.0, default=None, metavar="S",
                   help="wait S seconds (default 5) for the receiver's echo ACK_<name> of each pose and check "
                        "it equals what was sent; a mismatch or no echo is an error (exit code 1)")
    p.add_argument("--stop-timeout-s", type=float, default=30.0, metavar="S",
                   help="on SIGTERM/SIGINT, finish pending localizations for at most S seconds (default 30)")
    p.add_argument("--no-report", dest="report", action="store_false",
                   help="skip drawing OUT/<uid>/report.html (without this flag every series gets its report)")


def _node_config(args, out_dir):
    from .scanner import NodeConfig

    igtl = None
    if args.igtl:
        igtl = resolve_network_target(args.igtl, "--igtl")
    elif args.igtl_ack is not None:
        raise InputError("--igtl-ack needs --igtl HOST:PORT (the receiver that echoes the pose)")
    return NodeConfig(out_dir=out_dir, idle_s=args.idle_s, frame=args.frame, method=args.method,
                      centre_method=args.centre_method, z_toward=args.z_toward, x_toward=args.x_toward,
                      series_filter=args.series_filter,
                      igtl=igtl, igtl_name=args.igtl_name, igtl_ack_s=args.igtl_ack,
                      stop_timeout_s=args.stop_timeout_s, report=args.report)


class _CurrentStderr(logging.StreamHandler):
    """A stream handler writing to whatever ``sys.stderr`` is when a line is logged (a
    node started again in one process, under a test runner's capture, keeps working)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass


def _node_logging(verbose: bool) -> None:
    """One timestamped line per event on stderr (logger ``zframe.scanner``)."""
    node_log = logging.getLogger("zframe.scanner")
    if not any(getattr(h, "_zframe_node", False) for h in node_log.handlers):
        handler = _CurrentStderr()
        handler.setFormatter(logging.Formatter("%(asctime)s zframe %(levelname)s: %(message)s"))
        handler._zframe_node = True
        node_log.addHandler(handler)
    node_log.setLevel(logging.DEBUG if verbose else logging.INFO)
    node_log.propagate = False
    from .scanner.logtext import install

    install(logging.getLogger("pynetdicom"))  # with -v its lines carry network text too
    if not verbose:
        logging.getLogger("pynetdicom").setLevel(logging.CRITICAL)  # the node logs every event itself


def _node_logging_of(name: str) -> None:
    """Logger ``name``'s lines go where the node's go (``listen --track``: zframe.tracking)."""
    node_log, other = logging.getLogger("zframe.scanner"), logging.getLogger(name)
    for h in node_log.handlers:
        if getattr(h, "_zframe_node", False) and h not in other.handlers:
            other.addHandler(h)
    other.setLevel(node_log.level)
    other.propagate = False


def _add_listen_parser(sub) -> None:
    p = sub.add_parser(
        "listen",
        help="DICOM node: receive MR series (C-STORE), localize each when complete, send the pose",
        description="A DICOM Storage SCP (MR, Enhanced MR; C-ECHO; Storage Commitment). Each instance is "
        "written to OUT/<SeriesInstanceUID>/dicom/ before it is acknowledged; when a series is due (no new "
        "instance for --idle-s, no open association still sending it) it is localized and OUT/<uid>/"
        "result.json, report.html and (ok, complete poses only) pose.txt are written; a complete series' "
        "pose goes to --igtl if given, an incomplete one (aborted transfer, refused instance, missing slices) "
        "never. Runs until SIGTERM/SIGINT, then exits 0 (1 if a pose could not be delivered or acknowledged).",
    )
    p.add_argument("--port", type=int, required=True, help="TCP port to listen on (0: any free port, logged)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 for the scanner's network)")
    p.add_argument("--ae-title", default="ZFRAME",
                   help="this node's AE title (default ZFRAME); associations calling another title are rejected")
    p.add_argument("--allow-ae", nargs="+", default=[], metavar="AE[@HOST]",
                   help="accept associations only from these callers: AE (that calling AE title from anywhere) "
                        "or AE@HOST (only from that address, CIDR network or host name); other addresses are "
                        "closed before they associate")
    p.add_argument("--tls-cert", metavar="FILE", help="serve DICOM over TLS with this certificate (PEM)")
    p.add_argument("--tls-key", metavar="FILE", help="the private key of --tls-cert (PEM)")
    p.add_argument("--tls-ca", metavar="FILE",
                   help="with TLS: callers must present a certificate signed by this CA (PEM)")
    # Defaults: zframe.scanner.Limits (not imported here: building the parser stays light).
    p.add_argument("--max-associations", type=int, metavar="N",
                   help="associations open at once, and connections waiting to associate at once (one more "
                        "closes the oldest waiting) (default 16)")
    p.add_argument("--acse-timeout-s", type=float, metavar="S",
                   help="a connection that has not asked for its association (or finished its TLS handshake) "
                        "within S seconds is closed (default 5)")
    p.add_argument("--dimse-timeout-s", type=float, metavar="S",
                   help="wait S seconds for a caller's answer to the node's requests (the storage commitment "
                        "report) (default 30)")
    p.add_argument("--network-timeout-s", type=float, metavar="S",
                   help="abort an association silent for S seconds; the series it was sending is incomplete "
                        "(default 60)")
    p.add_argument("--max-dataset-mb", type=float, metavar="MB",
                   help="largest data set accepted, MiB, as received and once inflated (default 64)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for received series and results")
    _add_node_arguments(p)
    _add_node_registration_arguments(p)
    t = p.add_argument_group("tracking (issue 22: an update per received instance; zframe.scanner.tracks)")
    t.add_argument("--track", action="store_true",
                   help="also track each received instance of a localized series (one tracker per series, in "
                   "arrival order): one JSON line per update in OUT/<uid>/track.jsonl, the schema of zframe track "
                   "--out; the C-STORE response never waits for the tracker")
    t.add_argument("--track-queue", type=int, default=32, metavar="N",
                   help="instances waiting for the tracker at most; beyond, the oldest is not tracked (logged; "
                   "it is stored and localized as usual) (default 32)")
    t.add_argument("--track-series", type=int, default=4, metavar="N",
                   help="series tracked at once; a new one closes the least recently updated track (default 4)")
    t.add_argument("--track-igtl", metavar="HOST:PORT",
                   help="send the newest tracked series' updates (TRANSFORM frame_to_ras, STRING <name>State) to "
                   "this OpenIGTLink receiver, as zframe track --igtl does")
    t.add_argument("--track-igtl-name", default="ZFrameTrack", metavar="NAME",
                   help="TRANSFORM device name of --track-igtl (default ZFrameTrack; --igtl-name names the "
                   "complete series' pose)")
    t.add_argument("--track-igtl-every", action="store_true",
                   help="a TRANSFORM for every update with a pose (default: settled poses only)")
    p.set_defaults(func=_run_listen)


def _track_config(args):
    """``listen --track``'s settings (None without ``--track``)."""
    from .scanner.tracks import TrackConfig

    extra = [flag for flag, given in (("--track-igtl", args.track_igtl), ("--track-igtl-every", args.track_igtl_every),
                                      ("--track-queue", args.track_queue != 32),
                                      ("--track-series", args.track_series != 4),
                                      ("--track-igtl-name", args.track_igtl_name != "ZFrameTrack")) if given]
    if not args.track:
        if extra:
            one = len(extra) == 1
            raise InputError(f"{', '.join(extra)} {'needs' if one else 'need'} --track (tracking each received "
                             f"instance); add --track or leave {'it' if one else 'them'} out")
        return None
    igtl = resolve_network_target(args.track_igtl, "--track-igtl") if args.track_igtl else None
    return TrackConfig(queue=args.track_queue, max_series=args.track_series, igtl=igtl,
                       igtl_name=args.track_igtl_name, igtl_every=args.track_igtl_every)


def _run_listen(args) -> int:
    from .scanner import StorageSCP, run_until_signal

    _node_logging(args.verbose)
    from .scanner import Limits

    given = {"max_associations": args.max_associations, "acse_timeout_s": args.acse_timeout_s,
             "dimse_timeout_s": args.dimse_timeout_s, "network_timeout_s": args.network_timeout_s,
             "max_dataset_bytes": None if args.max_dataset_mb is None else int(round(args.max_dataset_mb * 2**20))}
    limits = Limits(**{k: v for k, v in given.items() if v is not None})
    config = _with_registration(_node_config(args, args.out), args, args.ae_title)
    track = _track_config(args)
    if track is not None:
        import dataclasses

        config = dataclasses.replace(config, track=track)
        _node_logging_of("zframe.tracking")  # (the tracker's own lines: a clock jump, an unexpected error)
    node = StorageSCP(config, host=args.host, port=args.port, ae_title=args.ae_title, allow_ae=args.allow_ae,
                      limits=limits, tls_cert=args.tls_cert, tls_key=args.tls_key, tls_ca=args.tls_ca)
    return run_until_signal(node)


def _add_watch_parser(sub) -> None:
    p = sub.add_parser(
        "watch",
        help="localize each series a scanner exports into a folder, once its files stop changing",
        description="Watch DIR (recursively, read only): when the files of a series stopped changing for "
        "--idle-s, localize it and write OUT/<uid>/result.json, report.html and (ok poses only) pose.txt; "
        "send the pose to --igtl if given. Runs until SIGTERM/SIGINT.",
    )
    p.add_argument("dir", metavar="DIR", help="the folder the scanner exports into")
    p.add_argument("--out", metavar="DIR2", help="results folder (default DIR/zframe-results, not watched)")
    _add_node_arguments(p)
    _add_node_registration_arguments(p)
    p.set_defaults(func=_run_watch)


def _run_watch(args) -> int:
    from pathlib import Path

    from .scanner import DEFAULT_OUT_NAME, FolderWatcher, run_until_signal

    _node_logging(args.verbose)
    out = Path(args.out) if args.out else Path(args.dir) / DEFAULT_OUT_NAME
    return run_until_signal(FolderWatcher(args.dir, _with_registration(_node_config(args, out), args)))


def _add_node_registration_arguments(p) -> None:
    """The node's registration objects (issue 25): OUT/<uid>/registration.dcm, --store-to."""
    p.add_argument("--store-to", metavar="AE@HOST:PORT",
                   help="C-STORE each complete series' registration.dcm (the pose as a DICOM Spatial Registration) "
                   "to this archive, in the background with retries, e.g. PACS@10.1.2.3:104")
    p.add_argument("--sro-frame-uid", metavar="UID",
                   help="Frame of Reference UID of the Z-frame in registration.dcm (default: one derived from the "
                   "frame model's geometry)")


def _with_registration(config, args, calling_ae: str = "ZFRAME"):
    """``config`` with the registration options of ``listen`` / ``watch``."""
    import dataclasses

    from .scanner.archive import RegistrationConfig, parse_store_to

    target = parse_store_to(args.store_to) if args.store_to else None
    return dataclasses.replace(config, registration=RegistrationConfig(
        frame_uid=args.sro_frame_uid, store_to=target, calling_ae_title=calling_ae))


def _add_track_parser(sub) -> None:  # issue 22: the parser and handler live in zframe.tracking.command
    from .tracking.command import add_track_parser

    add_track_parser(sub, _run_track)


def _run_track(args) -> int:
    from .tracking.command import run_track

    return run_track(args, check_outputs=_check_outputs, emit=_emit, wrote=_wrote)


# Each entry adds one subcommand parser and sets ``func`` (args -> exit code) on it.
# --- subcommands: begin ---
_SUBCOMMANDS: list = [
    _add_localize_parser,
    _add_demo_parser,
    _add_phantom_parser,
    _add_bench_parser,
    _add_calibrate_parser,  # issue 11
    _add_listen_parser,
    _add_watch_parser,
    _add_track_parser,  # issue 22
]
# --- subcommands: end ---


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the message (so that a caller
    that redirects stderr, or a test capturing it, sees the lines)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # logging.StreamHandler sets it; the property decides
        pass


def _configure_zframe_log(verbose: bool) -> None:
    """zframe's own log lines (logger ``zframe``): INFO and up with -v, warnings otherwise,
    on stderr, whatever the process's root logger was set up to do before."""
    log = logging.getLogger("zframe")
    if not any(getattr(h, "_zframe_cli", False) for h in log.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("zframe: %(levelname)s: %(message)s"))
        handler._zframe_cli = True
        log.addHandler(handler)
        log.propagate = False
    log.setLevel(logging.INFO if verbose else logging.WARNING)


#: OpenBLAS's worker threads in a fresh zframe process: one. The pipeline's matrices are
#: 6 x 6 to a few hundred rows, too small to share out, and OpenBLAS's idle threads spin
#: beside each product: 0.25 s of CPU in ``zframe localize`` of the demo (0.64 s against
#: 0.39 s, the same wall time, issue 21), taken from whatever else shares the machine.
#: Set before numpy is imported, and only where the user has not set it.
_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "1")


def main(argv: list[str] | None = None) -> int:
    if "numpy" not in sys.modules:  # a fresh process (a script or test that imported numpy keeps its own)
        os.environ.setdefault(*_BLAS_THREADS)
    parser = _build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "command_line"):
        raw = sys.argv[1:] if argv is None else list(argv)
        import shlex

        args.command_line = " ".join(["zframe", *(shlex.quote(str(a)) for a in raw)])
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="zframe: %(levelname)s: %(message)s",
    )
    _configure_zframe_log(args.verbose)
    if not args.verbose:
        # pydicom reports every odd value it meets; zframe's own messages say what matters.
        logging.getLogger("pydicom").setLevel(logging.ERROR)
    try:
        return int(args.func(args))
    except InputError as exc:
        _error_line(f"zframe: error: {exc}")
        return EXIT_BAD_INPUT
    except LocalizationError as exc:
        _error_line(f"zframe: FAILED: {exc}")
        return EXIT_NO_POSE
    except KeyboardInterrupt:
        _error_line("zframe: interrupted")
        return 130
    except MemoryError:
        from .io import MAX_VOXELS_ENV

        if args.verbose:
            import traceback

            traceback.print_exc(file=sys.stderr)
        _error_line("zframe: error: out of memory: the input needs more memory than is available "
                    f"(zframe's size limit is set by {MAX_VOXELS_ENV}); pass fewer slices")
        return EXIT_BAD_INPUT
    except Exception as exc:  # no traceback for the user unless asked for with -v
        if args.verbose:
            import traceback

            traceback.print_exc(file=sys.stderr)
            hint = "the traceback is above"
        else:
            hint = "run with -v for the traceback"
        _error_line(f"zframe: error: unexpected {type(exc).__name__}: {exc} (the input could not be "
                    f"processed; {hint}, and report it if the input looks valid)")
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
