"""NRRD (.nrrd, .nhdr with detached data): space, space directions and origin required."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..volume import Volume, spacing_problem
from ._common import MAX_HEADER_BYTES, _VoxelBudget, _inflate, _inflated_size, _prod, _short, _volume_from_ijk_affine


_NRRD_SPACES = {
    "left-posterior-superior": np.array([1.0, 1.0, 1.0]),
    "lps": np.array([1.0, 1.0, 1.0]),
    "right-anterior-superior": np.array([-1.0, -1.0, 1.0]),
    "ras": np.array([-1.0, -1.0, 1.0]),
    "left-anterior-superior": np.array([1.0, -1.0, 1.0]),
    "las": np.array([1.0, -1.0, 1.0]),
}
_NRRD_UNITS_MM = {"mm": 1.0, "millimeter": 1.0, "millimeters": 1.0, "cm": 10.0, "m": 1000.0, "meter": 1000.0,
                  "um": 1e-3, "micron": 1e-3, "µm": 1e-3, "": 1.0}


def _nrrd_data_path(header_path: Path, data_file: str) -> Path:
    p = Path(data_file)
    return p if p.is_absolute() else header_path.parent / p


def _load_nrrd(path: Path, budget: _VoxelBudget) -> Volume:
    import nrrd

    try:
        with open(path, "rb") as fh:
            header = nrrd.read_header(fh)
            data_start = fh.tell()
    except Exception as exc:
        raise InputError(f"{path}: not a readable NRRD file ({_short(exc)})") from None
    # 1. Sizes, before anything is allocated.
    try:
        sizes = [int(s) for s in np.atleast_1d(header["sizes"])]
        dtype = np.dtype(nrrd.reader._determine_datatype(header))
    except Exception as exc:
        raise InputError(f"{path}: NRRD header has no usable 'sizes'/'type' ({_short(exc)})") from None
    if int(header.get("dimension", len(sizes))) != len(sizes) or any(s < 1 for s in sizes):
        raise InputError(f"{path}: NRRD sizes {sizes} do not match dimension {header.get('dimension')}")
    if dtype.kind not in "iuf":
        raise InputError(f"{path}: NRRD type {header.get('type')!r} is not a grey-level image")
    # 2. Geometry: a patient space, one direction per spatial axis, an origin.
    space = str(header.get("space", "")).lower()
    if space not in _NRRD_SPACES:
        raise InputError(
            f"{path}: NRRD 'space' field is {space or 'missing'!r}; zframe needs a patient space "
            "(left-posterior-superior or right-anterior-superior) to place the image"
        )
    missing = [k for k in ("space directions", "space origin") if header.get(k) is None]
    if missing:
        raise InputError(f"{path}: NRRD header lacks {' and '.join(repr(m) for m in missing)}; "
                         "the image cannot be placed in patient space")
    try:
        dirs = np.array([d if d is not None else [np.nan] * 3 for d in header["space directions"]], float)
        origin = np.asarray(header["space origin"], float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: NRRD 'space directions'/'space origin' unreadable ({_short(exc)})") from None
    if dirs.ndim != 2 or dirs.shape != (len(sizes), 3) or origin.shape != (3,):
        raise InputError(f"{path}: NRRD has {len(sizes)} axes; 'space directions' must give one 3-vector per "
                         f"axis ('none' for a non-spatial axis) and 'space origin' one 3-vector")
    spatial_axes = [i for i in range(len(sizes)) if np.isfinite(dirs[i]).all()]
    other_axes = [i for i in range(len(sizes)) if i not in spatial_axes]
    bad = [i for i in other_axes if not np.isnan(dirs[i]).all()]
    if bad:
        raise InputError(f"{path}: NRRD 'space directions' of axis {bad[0]} is not finite")
    if any(sizes[i] != 1 for i in other_axes):
        raise InputError(f"{path}: NRRD has non-spatial axes {other_axes} of sizes "
                         f"{[sizes[i] for i in other_axes]} (colour, time, ...); zframe reads one grey 3D image")
    if len(spatial_axes) not in (2, 3):
        raise InputError(f"{path}: NRRD has {len(spatial_axes)} spatial axes; zframe needs 2 or 3")
    if not np.isfinite(origin).all():
        raise InputError(f"{path}: NRRD 'space origin' {origin.tolist()} is not finite")
    spatial_sizes = [sizes[i] for i in spatial_axes]
    budget.claim(_prod(spatial_sizes), path, f"the NRRD header (sizes {' x '.join(map(str, sizes))})")
    units = [str(u).strip().lower() for u in (header.get("space units") or [])]
    unknown = [u for u in units if u not in _NRRD_UNITS_MM]
    if unknown or len(set(_NRRD_UNITS_MM[u] for u in units)) > 1:
        raise InputError(f"{path}: NRRD 'space units' {units} are not one length unit (mm)")
    scale = _NRRD_UNITS_MM[units[0]] if units else 1.0
    flip = _NRRD_SPACES[space]
    a = np.eye(4)
    a[:3, :2] = (dirs[spatial_axes[:2]] * flip * scale).T
    a[:3, 3] = origin * flip * scale
    warnings = []
    thick = _nrrd_thickness(header, spatial_axes, scale, path)
    if len(spatial_axes) == 3:
        a[:3, 2] = dirs[spatial_axes[2]] * flip * scale
    else:  # one slice: its normal, scaled by the thickness when known
        n = np.cross(a[:3, 0], a[:3, 1])
        a[:3, 2] = n / np.linalg.norm(n) * (thick or 1.0)
        if thick is None:
            warnings.append(f"{path}: a single NRRD slice without 'thicknesses'; assuming 1 mm")
    if scale != 1.0:
        warnings.append(f"{path}: coordinates are in {units[0]}; converted to mm")
    # 3. The data, bounded by the claim.
    data = _nrrd_data(path, header, data_start, sizes, dtype)
    data = data.reshape(spatial_sizes + [1] * (3 - len(spatial_sizes)), order="F") if other_axes or \
        len(spatial_sizes) == 2 else data
    return _volume_from_ijk_affine(data, a, str(path), thickness=thick, meta={"format": "nrrd"},
                                   warnings=warnings)


def _nrrd_thickness(header, spatial_axes, scale, path):
    if "thicknesses" not in header:
        return None
    try:
        t = [float(x) for x in np.atleast_1d(header["thicknesses"])]
    except (TypeError, ValueError):
        return None
    k = spatial_axes[2] if len(spatial_axes) == 3 else spatial_axes[-1] + 1
    if k >= len(t) or not np.isfinite(t[k]):
        return None
    problem = spacing_problem(t[k] * scale)
    if problem is not None:
        raise InputError(f"{path}: NRRD 'thicknesses' of the slice axis {problem}; the header is broken")
    return t[k] * scale


def _nrrd_data(path: Path, header, data_start: int, sizes, dtype) -> np.ndarray:
    """The NRRD data as a Fortran-ordered (x fastest) array of ``sizes``, reading or
    decompressing no more than the sizes claim (plus the byte skip)."""
    n = _prod(sizes)
    n_bytes = n * dtype.itemsize
    encoding = str(header.get("encoding", "raw")).lower()
    codecs = {"raw": None, "gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2",
              "ascii": "text", "text": "text", "txt": "text"}
    if encoding not in codecs:
        raise InputError(f"{path}: NRRD encoding {encoding!r} is not supported (raw, gzip, bzip2, ascii)")
    codec = codecs[encoding]
    data_file = header.get("datafile", header.get("data file"))
    source = path
    if data_file is not None:
        data_file = str(data_file)
        if data_file.upper().startswith("LIST") or " " in data_file.strip():
            raise InputError(f"{path}: NRRD 'data file' {data_file!r} lists several files; zframe reads one "
                             "data file: save the image as a single .nrrd")
        source = _nrrd_data_path(path, data_file)
        if not source.is_file():
            raise InputError(f"{path}: NRRD data file {source} does not exist or is not a regular file")
        data_start = 0
    try:
        line_skip = int(header.get("lineskip", header.get("line skip", 0)))
        byte_skip = int(header.get("byteskip", header.get("byte skip", 0)))
    except (TypeError, ValueError):
        raise InputError(f"{path}: NRRD 'line skip'/'byte skip' is not an integer") from None
    if line_skip < 0 or byte_skip < -1 or byte_skip > MAX_HEADER_BYTES:
        raise InputError(f"{path}: NRRD 'line skip' {line_skip} / 'byte skip' {byte_skip} out of range")
    size = source.stat().st_size
    with open(source, "rb") as fh:
        fh.seek(data_start)
        for _ in range(line_skip):
            fh.readline(MAX_HEADER_BYTES)
        if codec is None:
            if byte_skip == -1:
                start = size - n_bytes
            else:
                start = fh.tell() + byte_skip
            if start < 0 or size - start < n_bytes:
                raise InputError(
                    f"{source}: the NRRD header claims {n_bytes:,} bytes of {dtype} data (sizes "
                    f"{' x '.join(map(str, sizes))}), but the file holds {max(size - max(start, 0), 0):,} after the "
                    "header: truncated, or the header is wrong"
                )
            fh.seek(start)
            data = np.fromfile(fh, dtype, count=n)
        elif codec == "text":
            data = np.fromfile(fh, dtype, count=n, sep=" ")
        else:
            if byte_skip == -1:  # the data are the last n_bytes of the decompressed stream
                total = _inflated_size(fh, codec, n_bytes + MAX_HEADER_BYTES, source, f"the {encoding} data")
                fh.seek(data_start)
                for _ in range(line_skip):
                    fh.readline(MAX_HEADER_BYTES)
                byte_skip = total - n_bytes
                if byte_skip < 0:
                    raise InputError(f"{source}: the {encoding} data holds {total:,} bytes; the header claims "
                                     f"{n_bytes:,}")
            raw = _inflate(fh, byte_skip + n_bytes, codec, source, f"the {encoding} data")
            data = np.frombuffer(raw, dtype, count=n, offset=byte_skip)
    if data.size != n:
        raise InputError(f"{source}: the NRRD data holds {data.size:,} values; the header claims {n:,} "
                         f"(sizes {' x '.join(map(str, sizes))})")
    return data.reshape(sizes, order="F")


