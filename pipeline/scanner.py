"""Scanner output as an :class:`~pipeline.sequence.ImageSequence`: DICOM cine folders and NIfTI cine files.

``load_study`` (pipeline/load.py) sends here every input that is not a study folder (no meta.json).
Every way such input can be wrong is a :class:`~pipeline.sequence.StudyError` naming the file and the
tag; nothing is written anywhere.

DICOM
-----
A folder, searched recursively (hidden files skipped), of DICOM files with or without a ``.dcm``
suffix, or one DICOM file. A file is DICOM when it carries the ``DICM`` marker, or (without it) when
its name ends in .dcm/.dicom/.ima or has no suffix and pydicom reads it; files that are not DICOM
images (other files, a DICOMDIR, reports without Rows) are skipped and counted. Classic single-frame
images (one image per file) and enhanced multi-frame files (Enhanced MR Image Storage: attributes from
each frame's Per-Frame Functional Groups (5200,9230) item, else the Shared Functional Groups
(5200,9229), else the top level) are read; each 2-D image or frame is an *image* below.

1. Images are grouped by SeriesInstanceUID (0020,000E) and, within a series, into *image sets* of one
   kind, magnitude or phase contrast (see below), and one velocity encoding.
2. Slices: the images of a set are grouped by their position along the slice normal, ``n . IPP`` in
   mm, with ``n`` = row direction x column direction of ImageOrientationPatient (0020,0037) (enhanced:
   PlaneOrientationSequence) and IPP = ImagePositionPatient (0020,0032) (enhanced:
   PlanePositionSequence), both in DICOM patient coordinates (LPS); where either tag is missing, by
   SliceLocation (0020,1041). Slices are sorted by increasing position. ``slice`` (``--slice K``) is
   the K-th of them, 0-based (every message names a slice by this index); the default is the middle
   one, index ``n // 2``: on a short-axis stack from base to apex, the mid-ventricular slice.
   ``slice_location_mm`` (``--slice-location MM``) is matched against both positions a slice has, its
   position along the normal and its SliceLocation tag (scanner-defined: GE writes the coordinate on
   the patient axis nearest the normal, so on an oblique stack the two differ), and picks the slice
   nearest on a basis where it lies within half that basis's slice spacing; ``slice_info`` says which
   basis matched (``matched_basis``). A location no slice matches, or one near different slices on
   the two bases (unless it matches one of them to 0.1 mm), is refused, listing every slice's
   positions. ``elastomap inspect-study`` shows the positions on both bases.
3. Phases of a slice are ordered by TriggerTime (0018,1060) (enhanced: NominalCardiacTriggerDelayTime
   (0020,9153) in CardiacSynchronizationSequence or FrameContentSequence, or a TriggerTime there).
   Without trigger times they are ordered by InstanceNumber (0020,0013) (enhanced: TemporalPositionIndex
   (0020,9128), then frame order) and the frame interval must be given (``--frame-interval S``).
4. Frame interval = the median difference of the slice's trigger times (ms -> s). Frames are taken as
   evenly spaced, ``times = interval * arange(T)`` from 0 at the first phase (a warning says when the
   trigger times are not); the trigger times themselves are kept in ``slice_info["trigger_times_ms"]``.
5. Pixel spacing (row, col) = PixelSpacing (0028,0030) (enhanced: PixelMeasuresSequence): the first
   value is the distance between rows, the second between columns. Pixel values are rescaled by
   RescaleSlope / RescaleIntercept (0028,1053 / 0028,1052) (enhanced: PixelValueTransformationSequence);
   the magnitude is then divided by its 99.5th percentile, as for study folders. Rows and columns are
   kept as stored: row index downward = y, column index rightward = x (SPEC section 3).

Phase contrast
--------------
An image is phase contrast when its ImageType (0008,0008) (enhanced: FrameType (0008,9007)) holds one
of the values P, PHASE, VELOCITY, VELOCITY MAP or PHASE MAP (Siemens and Philips write P), when
ComplexImageComponent (0008,9208) is PHASE, or when GE's image-type tag (0043,102F) is 1. Real and
imaginary images (GE 2 / 3, ComplexImageComponent REAL / IMAGINARY) are ignored; everything else is
magnitude. Phase sets pair with the chosen magnitude set when their images have the same size and
orientation and one of their slices lies at the chosen slice's position (within a quarter of the
slice thickness, at least 0.5 mm), with as many phases.

VENC, first found, converted to mm/s:

- VelocityEncodingMaximumValue (0018,9217) (or the absolute VelocityEncodingMinimumValue (0018,9091)),
  cm/s, standard, at the top level or in an MR Velocity Encoding Sequence (0018,9197) item;
- Siemens: the SequenceName (0018,0024) suffix ``_v<VENC><dir>``, e.g. ``*fl2d1_v150in`` = 150 cm/s;
- GE: the private tag (0019,10CC), mm/s;
- Philips: the private tag (2001,101A) "PC velocity", cm/s per direction (the largest is taken);
- else the ``venc`` setting (``--venc MM_S``); a phase pair that needs decoding without any is an error.

Pixel values to velocity: Philips phase images hold cm/s after the rescale, GE's mm/s, an image with a
Real World Value Mapping (0040,9096) in cm/s or mm/s those units; any other phase image (Siemens and
the rest) is phase-encoded: the stored range maps linearly onto [-VENC, +VENC), i.e. after the rescale
``v = VENC * (r - c) / (slope * 2**(B - 1))`` with B = BitsStored and c the rescaled middle of the
stored range (Siemens 12-bit, slope 2, intercept -4096: ``v = VENC * r / 4096``).

Sign convention. A velocity value is positive for motion along the encoding direction (the DICOM rule
for VelocityEncodingDirection (0018,9090)). The direction is read from (0018,9090) (a unit vector in
LPS patient coordinates), else from the Siemens SequenceName suffix: ``rl`` = +x (towards the
patient's left), ``ap`` = +y (posterior), ``fh`` = +z (head), ``in`` = through-plane. In the returned
sequence ``velocity[:, 0]`` is positive towards increasing column index (x) and ``velocity[:, 1]``
towards increasing row index (y, downward), as in a study folder (SPEC section 4): an encoding direction
within 11 degrees of the image row or column direction supplies that component, with its sign.
In-plane motion needs two phase sets, one for each image axis, with one VENC; when the folder holds
only through-plane (or only one in-plane, or an oblique, or an unknown-direction) encoding the magnitude
is loaded alone and ``ImageSequence.warnings`` says why.

NIfTI
-----
A ``.nii`` / ``.nii.gz`` file, or a folder holding exactly one (and no meta.json), read with nibabel
(scl_slope / scl_inter applied). Voxel axes (i, j[, k], t): a 4-D image is (X, Y, Z, T) with slices
along k; a 3-D image is (X, Y, T), one slice. The frame of slice k at time t is ``data[:, :, k, t].T``:
**rows are voxel axis j, columns are voxel axis i** (never swapped), and each of the two is reversed
when its direction (the affine column, turned from NIfTI's RAS into DICOM's LPS by negating x and y)
points mostly to the patient's right, anterior or superior, so that columns and rows run towards left,
posterior or inferior as in the standard DICOM display (axial: columns to the left, rows posterior;
coronal and sagittal: rows to the feet). An image with an identity affine (RAS) is therefore reversed
in both axes, as radiological viewers show it. Spacing (row, col) = the lengths of affine columns j
and i, in mm (the header's spatial unit: m and um are converted, unknown is taken as mm).
Frame interval: pixdim[4] (4-D) or pixdim[3] (3-D) in the header's time unit (s, ms, us); when the time
unit is unknown (nibabel's default, with pixdim 1) the ``frame_interval_s`` setting must give it, else
the image counts as having no time axis. Slices k are sorted by position (the slice centre's world
coordinate along the k axis, mm, the only basis ``slice_location_mm`` is matched on), so ``slice`` = k;
the default is ``Z // 2``.
"""
from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from elastomap.pipeline.sequence import ImageSequence, StudyError, check_velocity_not_wrapped

NIFTI_SUFFIXES = (".nii", ".nii.gz")
DICOM_SUFFIXES = (".dcm", ".dicom", ".ima")
PHASE_TYPES = {"P", "PHASE", "VELOCITY", "VELOCITY MAP", "PHASE MAP"}
GE_IMAGE_TYPE = (0x0043, 0x102F)  # 0 magnitude, 1 phase, 2 real, 3 imaginary
GE_VENC = (0x0019, 0x10CC)  # mm/s
PHILIPS_VENC = (0x2001, 0x101A)  # cm/s, one value per direction
SIEMENS_VENC = re.compile(r"_v(\d+(?:\.\d+)?)(in|rl|ap|fh)?", re.IGNORECASE)
SIEMENS_DIRECTIONS = {"rl": (1.0, 0.0, 0.0), "ap": (0.0, 1.0, 0.0), "fh": (0.0, 0.0, 1.0)}
# A velocity encoding supplies an image component when its direction is within acos(0.98) = 11
# degrees of that image axis (real scans encode along the readout / phase axes exactly).
ALIGNED = 0.98
POSITION_TOL_MM = 0.1  # images of one slice share their position to rounding
# The two positions a DICOM slice has. SliceLocation is scanner-defined: GE writes the slice centre's
# coordinate on the patient axis nearest the normal (Sunnybrook: R-L, stepping 6.72 mm where the
# normal position steps 10 mm), so the two differ on every oblique stack.
NORMAL_BASIS = "position along the slice normal"
TAG_BASIS = "SliceLocation (0020,1041)"
NIFTI_BASIS = "position along the slice axis k (affine)"
# Why a file with one of these suffixes is not read, and what to do instead.
SUFFIX_HINTS = {
    **{suffix: f"{name} is not supported: convert the images to DICOM, NIfTI or a study folder of PNG / TIFF frames "
               f"(README, 'Scanner input'; SPEC section 4)"
       for suffix, name in ((".jpg", "JPEG"), (".jpeg", "JPEG"), (".bmp", "BMP"), (".gif", "GIF"), (".webp", "WebP"))},
    **dict.fromkeys((".png", ".tif", ".tiff", ".npy"),
                    "a frame of a study folder: put the frames in magnitude/ beside a meta.json (SPEC section 4)"),
    **dict.fromkeys((".zip", ".tar", ".tgz", ".gz", ".7z"), "an archive: unpack it and pass the folder"),
}
TIME_UNITS_S = {"sec": 1.0, "msec": 1e-3, "usec": 1e-6}
SPACE_UNITS_MM = {"mm": 1.0, "meter": 1000.0, "micron": 1e-3, "unknown": 1.0}


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Encoding:
    """How a phase-contrast image encodes velocity.

    venc_mm_s and the tag it came from (None, "" when the headers lack it); direction a unit vector
    in LPS patient coordinates, or None (unknown, or through-plane when ``through_plane``); values
    'phase' (stored range = [-VENC, VENC)), 'cm/s' or 'mm/s' (after ``value_map``, slope and intercept).
    """

    venc_mm_s: float | None
    venc_source: str
    direction: tuple | None
    through_plane: bool
    values: str
    value_map: tuple | None = None


@dataclass(frozen=True)
class DicomImage:
    """One 2-D image of a DICOM folder: a single-frame file, or frame ``frame`` of a multi-frame file."""

    path: Path
    frame: int | None
    series_uid: str
    series_number: int | None
    description: str
    modality: str
    manufacturer: str
    shape: tuple
    spacing_mm: tuple | None
    orientation: tuple | None
    position: tuple | None
    slice_location: float | None
    thickness_mm: float | None
    trigger_ms: float | None
    order: tuple
    kind: str
    encoding: Encoding | None
    rescale: tuple
    bits_stored: int
    signed: bool
    transfer_syntax: str

    @property
    def name(self) -> str:
        return str(self.path) if self.frame is None else f"{self.path} (frame {self.frame + 1})"


@dataclass
class Slice:
    """The images of one slice position, in phase order; ``location_mm`` as in the module docstring;
    ``slice_location_tag`` the SliceLocation (0020,1041) its images share, mm, or None (missing or unequal)."""

    location_mm: float | None
    images: list
    timed: bool
    slice_location_tag: float | None = None


@dataclass
class ImageSet:
    """The images of one series, one kind and one encoding, stacked into sorted slices."""

    images: list
    slices: list = field(default_factory=list)
    basis: str = ""
    problem: str = ""

    @property
    def first(self) -> DicomImage:
        return self.images[0]

    @property
    def label(self) -> str:
        first = self.first
        number = f"series {first.series_number}" if first.series_number is not None else "series (no number)"
        return f"{number} ({first.kind}, {short_uid(first.series_uid)})"

    @property
    def normal(self) -> np.ndarray | None:
        if self.first.orientation is None:
            return None
        o = np.asarray(self.first.orientation)
        n = np.cross(o[:3], o[3:])
        return n / np.linalg.norm(n)


def short_uid(uid: str) -> str:
    return uid if len(uid) <= 16 else f"...{uid[-12:]}"


# --------------------------------------------------------------------------- header reading


def _numbers(value) -> list[float]:
    """Finite floats of a DICOM value: a number, a multi-value, or the raw bytes of a private tag
    (backslash-separated text, else little-endian float32 values)."""
    if value is None:
        return []
    if isinstance(value, bytes):
        text = value.decode("ascii", "ignore").strip("\x00 ")
        if text and re.fullmatch(r"[0-9.eE+\-\\ ]+", text):
            return _numbers(text.split("\\"))
        return _numbers([float(v) for v in np.frombuffer(value, "<f4")]) if len(value) % 4 == 0 else []
    if isinstance(value, str | int | float):
        try:
            number = float(value)
        except ValueError:
            return []
        return [number] if math.isfinite(number) else []
    try:
        items = list(value)
    except TypeError:
        return []
    return [number for item in items for number in _numbers(item)[:1]]


def _number(value) -> float | None:
    """The first finite float of a DICOM value (a 2-byte private value is a little-endian int16), or None."""
    if isinstance(value, bytes) and len(value) == 2:
        return float(np.frombuffer(value, "<i2")[0])
    numbers = _numbers(value)
    return numbers[0] if numbers else None


class _Frame:
    """Attribute lookup for one image: its per-frame functional group item, the shared one, the top level."""

    def __init__(self, ds, index: int | None):
        self.ds = ds
        per_frame = ds.get("PerFrameFunctionalGroupsSequence")
        frames = int(_number(ds.get("NumberOfFrames")) or 1)
        self.frame_group = per_frame[index or 0] if per_frame is not None and len(per_frame) == frames else None
        shared = ds.get("SharedFunctionalGroupsSequence")
        self.shared = shared[0] if shared else None

    def item(self, sequence: str):
        """The first item of ``sequence`` in the frame's functional groups, the shared ones or the top level."""
        for holder in (self.frame_group, self.shared, self.ds):
            if holder is not None and sequence in holder and holder[sequence].value:
                return holder[sequence].value[0]
        return None

    def group(self, sequence: str, keyword: str):
        """``keyword`` of the first ``sequence`` item that has it (frame, shared, top level), or None."""
        for holder in (self.frame_group, self.shared, self.ds):
            if holder is not None and sequence in holder and holder[sequence].value:
                value = holder[sequence].value[0].get(keyword)
                if value is not None and value != "":
                    return value
        return None

    def get(self, sequence: str, keyword: str):
        """As :meth:`group`, falling back to the top-level attribute ``keyword``."""
        value = self.group(sequence, keyword)
        return self.ds.get(keyword) if value is None else value


def _image_kind(look: _Frame) -> str:
    ds = look.ds
    component = str(look.get("MRImageFrameTypeSequence", "ComplexImageComponent") or "").upper()
    if component in ("PHASE",):
        return "phase"
    if component in ("REAL", "IMAGINARY"):
        return "other"
    ge = ds.get(GE_IMAGE_TYPE)
    if ge is not None:
        code = _number(ge.value)
        if code == 1:
            return "phase"
        if code in (2, 3):
            return "other"
    types = look.group("MRImageFrameTypeSequence", "FrameType") or ds.get("ImageType") or []
    types = [types] if isinstance(types, str) else list(types)
    if any(str(v).strip().upper() in PHASE_TYPES for v in types):
        return "phase"
    return "magnitude"


def _encoding(look: _Frame, manufacturer: str) -> Encoding:
    """VENC, direction and pixel-value meaning of a phase-contrast image (module docstring)."""
    ds = look.ds
    venc, source, direction, through = None, "", None, False
    for keyword, tag in (("VelocityEncodingMaximumValue", "VelocityEncodingMaximumValue (0018,9217)"),
                         ("VelocityEncodingMinimumValue", "VelocityEncodingMinimumValue (0018,9091)")):
        number = _number(look.get("MRVelocityEncodingSequence", keyword))
        if number and venc is None:
            venc, source = 10.0 * abs(number), tag
    vector = np.asarray(_numbers(look.get("MRVelocityEncodingSequence", "VelocityEncodingDirection")), dtype=float)
    if len(vector) == 3 and np.linalg.norm(vector) > 0:
        direction = tuple(vector / np.linalg.norm(vector))
    sequence_name = str(look.get("MRAcquisitionSequence", "SequenceName") or "")
    match = SIEMENS_VENC.search(sequence_name)
    if match:
        if venc is None:
            venc, source = 10.0 * float(match.group(1)), f"SequenceName (0018,0024) {sequence_name!r}"
        suffix = (match.group(2) or "").lower()
        if direction is None and suffix == "in":
            through = True
        elif direction is None and suffix in SIEMENS_DIRECTIONS:
            direction = SIEMENS_DIRECTIONS[suffix]
    if venc is None and GE_VENC in ds and _number(ds[GE_VENC].value):
        venc, source = abs(_number(ds[GE_VENC].value)), "GE private tag (0019,10CC)"
    if venc is None and PHILIPS_VENC in ds:
        values = [abs(v) for v in _numbers(ds[PHILIPS_VENC].value) if v]
        if values:
            venc, source = 10.0 * max(values), "Philips private tag (2001,101A)"
    values, value_map = "phase", None
    mapping = look.item("RealWorldValueMappingSequence")
    units = mapping.get("MeasurementUnitsCodeSequence") if mapping is not None else None
    code = str(units[0].get("CodeValue", "")) if units else ""
    if code in ("cm/s", "mm/s"):
        values = code
        value_map = (float(mapping.get("RealWorldValueSlope", 1.0)), float(mapping.get("RealWorldValueIntercept", 0.0)))
    elif "philips" in manufacturer.lower():
        values = "cm/s"
    elif manufacturer.lower().startswith("ge"):
        values = "mm/s"
    return Encoding(venc, source, direction, through, values, value_map)


def _read_header(path: Path) -> tuple:
    """``(dataset, "", "")`` for a DICOM image file, else ``(None, kind, why)``: why it is not read, grouped
    by kind (its suffix, "unreadable as DICOM", "DICOM without an image") for :func:`unread_files`.

    Raises StudyError for a file with the DICM marker that pydicom cannot read (a corrupt DICOM file).
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    with open(path, "rb") as handle:
        marked = handle.read(132)[128:] == b"DICM"
    suffix = path.suffix.lower()
    if not marked and suffix not in DICOM_SUFFIXES and suffix != "":
        return None, suffix, SUFFIX_HINTS.get(suffix, f"not DICOM: no 'DICM' marker, and not named {', '.join(DICOM_SUFFIXES)}")
    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True, force=not marked)
    except (InvalidDicomError, OSError, ValueError, KeyError, TypeError, EOFError, AttributeError) as error:
        if marked:
            raise StudyError(f"{path} has the DICOM marker but cannot be read ({type(error).__name__}: {error}); "
                             f"the file is corrupt: replace or remove it") from error
        return None, "unreadable as DICOM", f"{type(error).__name__}: {error}"
    if not marked and "SOPClassUID" not in ds:
        # pydicom reads any bytes without the marker (force=True); without a SOP class they are not DICOM
        return None, "unreadable as DICOM", "no 'DICM' marker at byte 128, and no DICOM header (SOPClassUID) when read without it"
    if "Rows" not in ds or "Columns" not in ds:
        sop = ds.get("SOPClassUID") or getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", None)
        return None, "DICOM without an image", (f"{getattr(sop, 'name', sop) or 'no SOP class'}, no Rows / Columns "
                                                f"(0028,0010 / 0028,0011): not an image, or truncated")
    return ds, "", ""


def _images_of(path: Path, ds) -> list[DicomImage]:
    frames = int(_number(ds.get("NumberOfFrames")) or 1)
    meta = getattr(ds, "file_meta", None)
    syntax = str(meta.get("TransferSyntaxUID", "")) if meta is not None else ""
    manufacturer = str(ds.get("Manufacturer", "") or "")
    images = []
    for index in range(frames):
        look = _Frame(ds, index if frames > 1 else None)
        spacing = _numbers(look.get("PixelMeasuresSequence", "PixelSpacing"))
        orientation = _numbers(look.get("PlaneOrientationSequence", "ImageOrientationPatient"))
        position = _numbers(look.get("PlanePositionSequence", "ImagePositionPatient"))
        trigger = None
        for sequence, keyword in (("CardiacSynchronizationSequence", "NominalCardiacTriggerDelayTime"),
                                  ("FrameContentSequence", "NominalCardiacTriggerDelayTime"),
                                  ("FrameContentSequence", "TriggerTime")):
            trigger = _number(look.group(sequence, keyword))
            if trigger is not None:
                break
        if trigger is None and frames == 1:
            trigger = _number(ds.get("TriggerTime"))
            if trigger is None:
                trigger = _number(ds.get("NominalCardiacTriggerDelayTime"))
        temporal = _number(look.group("FrameContentSequence", "TemporalPositionIndex"))
        instance = _number(ds.get("InstanceNumber"))
        kind = _image_kind(look)
        slope = _number(look.get("PixelValueTransformationSequence", "RescaleSlope"))
        intercept = _number(look.get("PixelValueTransformationSequence", "RescaleIntercept"))
        number = _number(ds.get("SeriesNumber"))
        images.append(DicomImage(
            path=path, frame=index if frames > 1 else None,
            series_uid=str(ds.get("SeriesInstanceUID", "") or f"(no SeriesInstanceUID: {path.parent})"),
            series_number=None if number is None else int(number),
            description=str(ds.get("SeriesDescription", "") or ""),
            modality=str(ds.get("Modality", "") or ""), manufacturer=manufacturer,
            shape=(int(ds.Rows), int(ds.Columns)),
            spacing_mm=tuple(spacing) if len(spacing) == 2 and all(s > 0 for s in spacing) else None,
            orientation=tuple(orientation) if len(orientation) == 6 else None,
            position=tuple(position) if len(position) == 3 else None,
            slice_location=_number(ds.get("SliceLocation")),
            thickness_mm=_number(look.get("PixelMeasuresSequence", "SliceThickness")),
            trigger_ms=trigger,
            order=(temporal if temporal is not None else (instance or 0), index),
            kind=kind, encoding=_encoding(look, manufacturer) if kind == "phase" else None,
            rescale=(1.0 if slope is None else slope, 0.0 if intercept is None else intercept),
            bits_stored=int(_number(ds.get("BitsStored")) or _number(ds.get("BitsAllocated")) or 16),
            signed=int(_number(ds.get("PixelRepresentation")) or 0) == 1,
            transfer_syntax=syntax,
        ))
    return images


def candidate_files(path: Path) -> list[Path]:
    """``path`` itself when it is a file, else every file under it, hidden files and folders left out, sorted."""
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*")
                  if p.is_file() and not any(part.startswith(".") for part in p.relative_to(path).parts))


def scan_dicom(path: Path) -> tuple[list[DicomImage], int]:
    """Every DICOM image under ``path`` (a folder, searched recursively, or one file) and the number of
    other files skipped."""
    files = candidate_files(path)
    images, skipped = [], 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pydicom validates values as they are read: real headers break rules harmlessly
        for file in files:
            ds = _read_header(file)[0]
            if ds is None:
                skipped += 1
                continue
            images += _images_of(file, ds)
    return images, skipped


# --------------------------------------------------------------------------- series, slices, phases


def _set_key(image: DicomImage) -> tuple:
    if image.kind != "phase":
        return image.series_uid, image.kind
    e = image.encoding
    direction = None if e.direction is None else tuple(round(v, 3) for v in e.direction)
    return image.series_uid, image.kind, direction, e.through_plane, e.venc_mm_s


def image_sets(images: list[DicomImage]) -> list[ImageSet]:
    """Images grouped by series, kind and encoding, each stacked into slices; ordered by series number."""
    groups: dict = {}
    for image in images:
        groups.setdefault(_set_key(image), []).append(image)
    sets = [stack(ImageSet(members)) for members in groups.values()]
    return sorted(sets, key=lambda s: (s.first.series_number is None, s.first.series_number or 0,
                                       s.first.series_uid, s.first.kind != "magnitude"))


def stack(image_set: ImageSet) -> ImageSet:
    """Sort an image set into slices (by position along the normal, or SliceLocation) and phases."""
    images = image_set.images
    first = images[0]
    shapes = {im.shape for im in images}
    if len(shapes) > 1:
        image_set.problem = f"images of several sizes ({', '.join(f'{r}x{c}' for r, c in sorted(shapes))})"
    oriented = all(im.orientation is not None and im.position is not None for im in images)
    if oriented:
        reference = np.asarray(first.orientation)
        if any(not np.allclose(im.orientation, reference, atol=1e-3) for im in images):
            image_set.problem = image_set.problem or "images of several orientations (a localizer?)"
        normal = image_set.normal
        locations = [float(np.dot(normal, im.position)) for im in images]
        image_set.basis = NORMAL_BASIS
    elif all(im.slice_location is not None for im in images):
        locations = [im.slice_location for im in images]
        image_set.basis = TAG_BASIS
    else:
        locations = [None] * len(images)
        image_set.basis = "none (no ImagePositionPatient or SliceLocation)"
    order = sorted(range(len(images)), key=lambda i: (locations[i] or 0.0))
    groups: list = []
    for i in order:
        if groups and (locations[i] is None or locations[i] - groups[-1][0] <= POSITION_TOL_MM):
            groups[-1][1].append(images[i])
        else:
            groups.append((locations[i], [images[i]]))
    slices = []
    for location, members in groups:
        timed = all(im.trigger_ms is not None for im in members)
        members.sort(key=(lambda im: (im.trigger_ms, im.order)) if timed else (lambda im: im.order))
        tags = [im.slice_location for im in members]
        shared = None not in tags and max(tags) - min(tags) <= POSITION_TOL_MM
        slices.append(Slice(location, members, timed, tags[0] if shared else None))
    image_set.slices = slices
    return image_set


def _check_phases(image_set: ImageSet, chosen: Slice) -> None:
    images = chosen.images
    if chosen.timed:
        for a, b in zip(images, images[1:]):
            if abs(b.trigger_ms - a.trigger_ms) < 1e-6:
                where = ("" if chosen.location_mm is not None else
                         " and no ImagePositionPatient (0020,0032) or SliceLocation (0020,1041) tells slices apart")
                raise StudyError(
                    f"{a.name} and {b.name} of {image_set.label} share TriggerTime {a.trigger_ms:g} ms at one "
                    f"slice position{where}; a cine slice needs one image per phase (pick another series with --series)"
                )
    if len(images) < 2:
        raise StudyError(
            f"{images[0].name}: {image_set.label} holds a single phase at this slice (TriggerTime "
            f"{images[0].trigger_ms}); a cine needs at least 2 phases"
        )


def choose_magnitude(sets: list[ImageSet], series: str | None) -> ImageSet:
    """The magnitude set to read: the only one, or the one ``series`` names (SeriesInstanceUID or SeriesNumber)."""
    magnitude = [s for s in sets if s.first.kind == "magnitude"]
    if series is not None:
        named = [s for s in sets if series in (s.first.series_uid, str(s.first.series_number))]
        if not named:
            raise StudyError(f"--series {series!r} names no series of this folder; it holds:\n{series_table(sets)}")
        chosen = [s for s in named if s.first.kind == "magnitude"]
        if not chosen:
            raise StudyError(
                f"--series {series!r} is a {named[0].first.kind} series; name the magnitude series of the same slices "
                f"(phase series are paired with it):\n{series_table(sets)}"
            )
        return chosen[0]
    if len(magnitude) == 1:
        return magnitude[0]
    if not magnitude:
        raise StudyError(f"{sets[0].first.path.parent} holds no magnitude series, only:\n{series_table(sets)}")
    raise StudyError(
        f"{magnitude[0].first.path.parent} holds {len(magnitude)} magnitude series; pick one with --series NUMBER "
        f"or --series UID (setting 'series'):\n{series_table(sets)}"
    )


def slice_label(index: int, count: int) -> str:
    """How every message names a slice: by the 0-based index that ``--slice`` takes."""
    return f"slice {index} (0-based, of 0..{count - 1})"


@dataclass(frozen=True)
class SliceChoice:
    """The slice to read: its index into the sorted stack and how it was chosen; for ``--slice-location``
    also the basis (or bases, joined by 'and') it matched on and a line saying so for the warnings."""

    index: int
    chosen_by: str
    matched_basis: str | None = None
    note: str | None = None


def dicom_bases(image_set: ImageSet) -> dict:
    """The positions of each slice of ``image_set``, mm (None where unknown), keyed by basis name.

    The position the stack is sorted by (NORMAL_BASIS, or TAG_BASIS without ImagePositionPatient) and,
    when it is another one, SliceLocation, where every slice has its own value (a tag written alike on
    all slices tells none apart).
    """
    bases = {image_set.basis: [sl.location_mm for sl in image_set.slices]}
    tags = [sl.slice_location_tag for sl in image_set.slices]
    if image_set.basis != TAG_BASIS and None not in tags and np.all(np.diff(np.sort(tags)) > POSITION_TOL_MM):
        bases[TAG_BASIS] = tags
    return bases


def _half_spacing(positions: list, thickness_mm: float | None) -> float:
    """Half the median step between the known ``positions``, mm; a single slice: half its thickness."""
    known = np.sort([p for p in positions if p is not None])
    if len(known) > 1:
        return 0.5 * float(np.median(np.diff(known)))
    return 0.5 * thickness_mm if thickness_mm else POSITION_TOL_MM


def _positions_text(bases: dict) -> str:
    """Every slice's position on every basis, in slice order, for an error message."""
    count = len(next(iter(bases.values())))
    listed = "; ".join(f"{name} {', '.join('-' if p is None else f'{p:.2f}' for p in positions)} mm"
                       for name, positions in bases.items())
    return f"slices 0..{count - 1} lie at: {listed}"


def choose_slice(bases: dict, slice_index: int | None, slice_location_mm: float | None, where: str, *,
                 thickness_mm: float | None = None) -> SliceChoice:
    """The slice ``--slice`` or ``--slice-location`` names, else the middle one.

    Parameters
    ----------
    bases : dict
        Basis name -> the position of each sorted slice on it, mm (None where unknown); see ``dicom_bases``.
    slice_index, slice_location_mm
        At most one given. A location matches a basis when its nearest slice there is at most half that
        basis's slice spacing away; when two bases match different slices, the one matched to header
        rounding (POSITION_TOL_MM) wins, else the location is ambiguous.
    where : str
        Names the stack in messages.
    thickness_mm : float, optional
        Slice thickness: the spacing of a single-slice stack.

    Raises
    ------
    StudyError
        An index out of range; a location no slice matches, or two slices match alike (the message lists
        every slice's positions).
    """
    n = len(next(iter(bases.values())))
    if slice_index is not None:
        if not 0 <= slice_index < n:
            raise StudyError(f"{where}: --slice {slice_index} is out of range; it holds {n} slice{'s' if n != 1 else ''} "
                             f"(0 .. {n - 1})")
        return SliceChoice(slice_index, "--slice")
    if slice_location_mm is None:
        return SliceChoice(n // 2, "default (middle slice)")
    x = slice_location_mm
    if all(p is None for positions in bases.values() for p in positions):
        raise StudyError(f"{where}: no slice positions in the headers, so --slice-location cannot pick one; use --slice")
    hits = {}  # basis -> (index, distance mm)
    for name, positions in bases.items():
        known = [i for i, p in enumerate(positions) if p is not None]
        if known:
            i = min(known, key=lambda i: abs(positions[i] - x))
            if abs(positions[i] - x) <= _half_spacing(positions, thickness_mm):
                hits[name] = (i, abs(positions[i] - x))
    if not hits:
        raise StudyError(f"{where}: --slice-location {x:g} mm is farther than half the slice spacing from every slice; "
                         f"{_positions_text(bases)}; pass one of these or --slice K")
    if len({i for i, _ in hits.values()}) > 1:
        exact = {name: hit for name, hit in hits.items() if hit[1] <= POSITION_TOL_MM}
        if len(exact) != 1:
            named = " but ".join(f"slice {i} on {name} ({bases[name][i]:.2f} mm)" for name, (i, _) in hits.items())
            raise StudyError(f"{where}: --slice-location {x:g} mm is ambiguous: it is near {named}; "
                             f"{_positions_text(bases)}; pass --slice K or a position to 0.1 mm")
        hits = exact
    index = next(iter(hits.values()))[0]
    matched = " and ".join(hits)
    there = ", ".join(f"{name} {positions[index]:.2f} mm" for name, positions in bases.items()
                      if positions[index] is not None)
    note = f"--slice-location {x:g} mm matched {slice_label(index, n)} on {matched}: it lies at {there}"
    return SliceChoice(index, "--slice-location", matched, note)


def _position_tolerance(image: DicomImage) -> float:
    return max(0.5, 0.25 * (image.thickness_mm or 0.0))


def paired_phase(sets: list[ImageSet], magnitude: ImageSet, chosen: Slice) -> list[tuple[ImageSet, Slice]]:
    """The phase sets (with their slice) at the chosen magnitude slice: same size, orientation, position, phases."""
    first = magnitude.first
    normal = magnitude.normal
    pairs = []
    for image_set in sets:
        if image_set.first.kind != "phase" or image_set.problem or image_set.first.shape != first.shape:
            continue
        other = image_set.normal
        if (normal is None) != (other is None) or (normal is not None and abs(float(np.dot(normal, other))) < 0.999):
            continue
        for candidate in image_set.slices:
            here, there = candidate.images[0].position, chosen.images[0].position
            if normal is not None and here is not None and there is not None:
                same = abs(float(np.dot(normal, np.subtract(here, there)))) <= _position_tolerance(first)
            elif candidate.location_mm is not None and chosen.location_mm is not None:
                same = abs(candidate.location_mm - chosen.location_mm) <= _position_tolerance(first)
            else:
                same = len(image_set.slices) == 1 and len(magnitude.slices) == 1
            if same:
                if len(candidate.images) != len(chosen.images):
                    raise StudyError(
                        f"{candidate.images[0].name}: {image_set.label} has {len(candidate.images)} phases at the chosen "
                        f"slice but {magnitude.label} has {len(chosen.images)}; phase and magnitude need one image per phase each"
                    )
                pairs.append((image_set, candidate))
                break
    return pairs


# --------------------------------------------------------------------------- pixels


def read_pixels(images: list[DicomImage]) -> np.ndarray:
    """The stored pixel values of ``images``, (n, H, W) float64 (no rescale)."""
    import pydicom

    cache: dict = {}
    out = []
    for image in images:
        if image.path not in cache:
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ds = pydicom.dcmread(image.path, force=True)
                    array = ds.pixel_array
            except Exception as error:  # every decoder (or missing decoder) failure means the same: unreadable pixels
                from pydicom.uid import UID

                syntax = UID(image.transfer_syntax) if image.transfer_syntax else None
                named = f"{syntax.name} ({syntax})" if syntax is not None else "unknown"
                raise StudyError(
                    f"{image.path}: its pixel data cannot be decoded, transfer syntax {named} "
                    f"({type(error).__name__}: {error}); decompress the files (e.g. gdcmconv --raw, dcmdjpeg) or "
                    f"install a pydicom decoder for it (pylibjpeg, python-gdcm)"
                ) from error
            frames = array if image.frame is not None else array[None]
            if frames.ndim != 3 or frames.shape[1:] != image.shape:
                raise StudyError(f"{image.path}: pixel data of shape {array.shape} for {image.shape[0]} x {image.shape[1]} "
                                 f"grey images (colour images are not supported)")
            cache = {image.path: frames}  # one file at a time: a multi-frame file's frames come in a row
        out.append(cache[image.path][image.frame or 0])
    return np.stack(out).astype(np.float64)


def to_velocity(stored: np.ndarray, image: DicomImage, venc_mm_s: float | None) -> np.ndarray:
    """Stored phase-contrast values to velocity along the encoding direction, mm/s (module docstring)."""
    e = image.encoding
    slope, intercept = image.rescale
    if e.values in ("cm/s", "mm/s"):
        a, b = e.value_map if e.value_map is not None else (slope, intercept)
        return (stored * a + b) * (10.0 if e.values == "cm/s" else 1.0)
    rescaled = stored * slope + intercept
    centre = intercept + (0.0 if image.signed else slope * 2.0 ** (image.bits_stored - 1))
    return venc_mm_s * (rescaled - centre) / (slope * 2.0 ** (image.bits_stored - 1))


def _normalised(frames: np.ndarray, names: list) -> np.ndarray:
    """Magnitude frames divided by their 99.5th percentile, float32, as ``load_study`` does; constant frames refused."""
    for frame, name in zip(frames, names):
        if np.ptp(frame) == 0:
            raise StudyError(f"{name} is empty or constant (every pixel {frame.flat[0]:g})")
    peak = np.percentile(frames, 99.5)
    if not peak > 0:
        peak = np.abs(frames).max()
    return (frames / peak).astype(np.float32)


def frame_interval(trigger_ms: list, given_s: float | None, where: str, tag: str) -> tuple[float, list]:
    """Seconds between frames from trigger times in ms (median difference), else ``given_s``; and warnings."""
    if trigger_ms is None:
        if given_s is None:
            raise StudyError(f"{where} has no {tag}, so the frame interval is unknown; pass --frame-interval S "
                             f"(setting 'frame_interval_s')")
        return given_s, []
    steps = np.diff(np.asarray(trigger_ms, dtype=float))
    interval = float(np.median(steps)) / 1000.0
    found = []
    if not interval > 0:
        raise StudyError(f"{where}: the trigger times ({tag}) do not increase: {trigger_ms[:4]} ... ms")
    if np.max(np.abs(steps / 1000.0 - interval)) > 0.25 * interval:
        found.append(f"trigger times are not evenly spaced (steps {steps.min():.1f} to {steps.max():.1f} ms); frames are "
                     f"taken as {1000 * interval:.2f} ms apart")
    return interval, found


# --------------------------------------------------------------------------- DICOM study


def _velocity_components(pairs, chosen_mag: ImageSet) -> tuple[list, list]:
    """For each image axis (x = columns, y = rows) the (set, slice, sign) supplying it, and warnings."""
    found = []
    components: list = [None, None]
    if chosen_mag.first.orientation is not None:
        o = np.asarray(chosen_mag.first.orientation)
        axes = (o[:3], o[3:])
        normal = chosen_mag.normal
    else:
        axes = normal = None
    for image_set, chosen in pairs:
        e = image_set.first.encoding
        if e.through_plane:
            found.append(f"{image_set.label} encodes through-plane velocity (Siemens 'in'), which in-plane tracking cannot use")
            continue
        if e.direction is None or axes is None:
            found.append(f"{image_set.label}: its velocity-encoding direction is not in the headers (VelocityEncodingDirection "
                         f"(0018,9090) or a Siemens SequenceName _v<VENC>rl/ap/fh/in), so it is not used")
            continue
        d = np.asarray(e.direction)
        dots = [float(np.dot(d, axes[0])), float(np.dot(d, axes[1])), float(np.dot(d, normal))]
        best = int(np.argmax(np.abs(dots)))
        if abs(dots[best]) < ALIGNED:
            found.append(f"{image_set.label} encodes velocity obliquely to the image axes (direction {np.round(d, 3).tolist()}), "
                         f"which is not supported, so it is not used")
        elif best == 2:
            found.append(f"{image_set.label} encodes through-plane velocity, which in-plane tracking cannot use")
        elif components[best] is not None:
            found.append(f"{image_set.label} and {components[best][0].label} both encode image {'xy'[best]}; "
                         f"{components[best][0].label} is used")
        else:
            components[best] = (image_set, chosen, 1.0 if dots[best] > 0 else -1.0)
    return components, found


def load_dicom(path: Path, *, slice_index=None, slice_location_mm=None, venc=None, series=None,
               frame_interval_s=None) -> ImageSequence:
    """A DICOM cine folder (or file) as an ImageSequence, as the module docstring says."""
    images, _ = scan_dicom(path)
    if not images:
        raise StudyError(f"{path} holds no DICOM image")
    sets = image_sets(images)
    magnitude = choose_magnitude(sets, series)
    first = magnitude.first
    if magnitude.problem:
        raise StudyError(f"{first.name}: {magnitude.label} holds {magnitude.problem}; pick another series with --series:\n"
                         f"{series_table(sets)}")
    bases = dicom_bases(magnitude)
    choice = choose_slice(bases, slice_index, slice_location_mm, f"{path} ({magnitude.label})",
                          thickness_mm=first.thickness_mm)
    index = choice.index
    chosen = magnitude.slices[index]
    _check_phases(magnitude, chosen)
    members = chosen.images
    for image in members:
        if image.spacing_mm is None:
            raise StudyError(f"{image.name} lacks PixelSpacing (0028,0030) (enhanced: PixelMeasuresSequence); "
                             f"the pixel size in mm is needed")
    spacings = {image.spacing_mm for image in members}
    if len(spacings) > 1:
        raise StudyError(f"images of {magnitude.label} at one slice have different PixelSpacing (0028,0030): {sorted(spacings)}")
    trigger = [im.trigger_ms for im in members] if chosen.timed else None
    missing = next((im for im in members if im.trigger_ms is None), members[0])
    interval, found = frame_interval(trigger, frame_interval_s, missing.name, "TriggerTime (0018,1060)")
    found = ([choice.note] if choice.note else []) + found
    magnitude_frames = _normalised(
        read_pixels(members) * np.array([im.rescale[0] for im in members])[:, None, None]
        + np.array([im.rescale[1] for im in members])[:, None, None], [im.name for im in members])
    T = len(members)
    velocity, used_venc = None, None
    pairs = paired_phase(sets, magnitude, chosen)
    components, pc_found = _velocity_components(pairs, magnitude)
    found += pc_found
    if all(c is not None for c in components):
        vencs = []
        for image_set, _, _ in components:
            e = image_set.first.encoding
            value = e.venc_mm_s if e.venc_mm_s is not None else venc
            if value is None and e.values == "phase":
                raise StudyError(
                    f"{image_set.first.name}: {image_set.label} is phase contrast without a VENC in its headers "
                    f"(VelocityEncodingMaximumValue (0018,9217), Siemens SequenceName (0018,0024) _v<VENC>, GE (0019,10CC), "
                    f"Philips (2001,101A)); pass --venc MM_S (setting 'venc')"
                )
            vencs.append(value)
        if vencs[0] is not None and vencs[1] is not None and not math.isclose(vencs[0], vencs[1], rel_tol=1e-6):
            raise StudyError(f"the row and column velocity encodings ({components[0][0].label}, {components[1][0].label}) have "
                             f"different VENC ({vencs[0]:g} and {vencs[1]:g} mm/s); one VENC is needed for unwrapping")
        used_venc = next((v for v in vencs if v is not None), None)
        parts = []
        for image_set, phase_slice, sign in components:
            stored = read_pixels(phase_slice.images)
            parts.append(sign * np.stack([to_velocity(frame, image, used_venc)
                                          for frame, image in zip(stored, phase_slice.images)]))
        velocity = np.stack(parts, axis=1)
        if used_venc is not None:
            check_velocity_not_wrapped(velocity, magnitude_frames, used_venc,
                                       where=f"{components[0][0].label} and {components[1][0].label}")
    elif pairs:
        have = [c[0].label for c in components if c is not None]
        found.append("in-plane velocity needs two phase series, one encoding the image rows and one the columns"
                     + (f" (only {have[0]} does)" if have else "") + "; loading the magnitude only")
    slice_info = {
        "format": "dicom", "series_uid": first.series_uid, "series_number": first.series_number,
        "series_description": first.description, "index": index, "count": len(magnitude.slices),
        "chosen_by": choice.chosen_by, "matched_basis": choice.matched_basis, "position_basis": magnitude.basis,
        "location_mm": chosen.location_mm, "slice_location_tag": members[0].slice_location, "trigger_times_ms": trigger,
        "files": [im.name for im in members[:1]] + ([f"... {T - 1} more"] if T > 1 else []),
        "velocity_series": [c[0].label for c in components if c is not None] if velocity is not None else [],
        # The slice's geometry (LPS, mm): ImageOrientationPatient, the direction cosines of increasing column
        # then of increasing row, and ImagePositionPatient, the centre of its first pixel.
        "orientation": None if members[0].orientation is None else [float(v) for v in members[0].orientation],
        "position": None if members[0].position is None else [float(v) for v in members[0].position],
    }
    return ImageSequence(
        magnitude=magnitude_frames, velocity=None if velocity is None else velocity.astype(np.float32),
        spacing_mm=tuple(float(s) for s in members[0].spacing_mm), times=interval * np.arange(T),
        pressure_kpa=None, infarct_mask=None, myocardium_mask=None, source=str(path.resolve()),
        venc_mm_s=used_venc if velocity is not None else None,
        warnings=tuple(found), slice_info=slice_info,
    )


# --------------------------------------------------------------------------- NIfTI


@dataclass(frozen=True)
class NiftiLayout:
    """How a NIfTI cine maps onto image frames (module docstring)."""

    shape: tuple
    slices: int
    frames: int
    flip_rows: bool
    flip_cols: bool
    spacing_mm: tuple
    locations_mm: tuple
    slice_step_mm: float
    interval_s: float | None
    interval_source: str

    def frame(self, data: np.ndarray, k: int, t: int) -> np.ndarray:
        image = data[:, :, k, t].T
        return image[::-1 if self.flip_rows else 1, ::-1 if self.flip_cols else 1]

    @property
    def axes(self) -> str:
        return (f"rows = voxel axis j{' reversed' if self.flip_rows else ''}, columns = voxel axis i"
                f"{' reversed' if self.flip_cols else ''}, slices = k, frames = t")


def _toward_left_posterior_inferior(direction_ras: np.ndarray) -> bool:
    """Whether an axis must be reversed so that it runs towards the patient's left, posterior or inferior."""
    lps = direction_ras * np.array([-1.0, -1.0, 1.0])
    m = int(np.argmax(np.abs(lps)))
    return bool(lps[m] > 0) if m == 2 else bool(lps[m] < 0)


def find_nifti(path: Path) -> Path | None:
    """The NIfTI file ``path`` is or (a folder) holds; None when there is none."""
    if path.is_file():
        return path if path.name.lower().endswith(NIFTI_SUFFIXES) else None
    found = sorted(p for p in path.iterdir() if p.is_file() and p.name.lower().endswith(NIFTI_SUFFIXES)
                   and not p.name.startswith("."))
    if len(found) > 1:
        raise StudyError(f"{path} holds {len(found)} NIfTI files ({', '.join(p.name for p in found)}); pass the file to read")
    return found[0] if found else None


def nifti_layout(image, path: Path, frame_interval_s: float | None) -> NiftiLayout:
    header = image.header
    shape = tuple(int(s) for s in image.shape)
    while len(shape) > 4 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) not in (3, 4):
        raise StudyError(f"{path}: a NIfTI image of shape {shape} has no time axis; a cine must be (X, Y, T) or (X, Y, Z, T)")
    space, time = header.get_xyzt_units()
    pixdim = np.asarray(header["pixdim"], dtype=float)
    step = pixdim[4] if len(shape) == 4 else pixdim[3]
    time_dim = "pixdim[4]" if len(shape) == 4 else "pixdim[3]"
    if time in TIME_UNITS_S and step > 0:
        interval, source = float(step) * TIME_UNITS_S[time], f"{time_dim} = {step:g} {time}"
    elif frame_interval_s is not None:
        interval, source = frame_interval_s, "--frame-interval"
    else:
        kind = "(X, Y, T)" if len(shape) == 3 else "(X, Y, Z, T)"
        raise StudyError(
            f"{path}: no time axis in the header (time unit {time!r} in xyzt_units, {time_dim} = {step:g}): if the image "
            f"is a cine {kind}, give the frame interval with --frame-interval S (setting 'frame_interval_s'); a volume "
            f"without time is not a cine"
        )
    affine = np.asarray(image.affine, dtype=float)
    unit = SPACE_UNITS_MM.get(space, 1.0)
    col_dir, row_dir, slice_dir = affine[:3, 0], affine[:3, 1], affine[:3, 2]
    spacing = (float(np.linalg.norm(row_dir)) * unit, float(np.linalg.norm(col_dir)) * unit)
    if not all(s > 0 for s in spacing):
        raise StudyError(f"{path}: the affine gives a zero pixel size {spacing} mm; the header's sform/qform is broken")
    Z = shape[2] if len(shape) == 4 else 1
    norm = np.linalg.norm(slice_dir)
    unit_k = slice_dir / norm if norm > 0 else np.zeros(3)
    centre = np.array([(shape[0] - 1) / 2, (shape[1] - 1) / 2, 0.0])
    locations = tuple(float(np.dot(affine[:3, :3] @ (centre + [0, 0, k]) + affine[:3, 3], unit_k)) * unit for k in range(Z))
    return NiftiLayout(shape, Z, shape[-1], _toward_left_posterior_inferior(row_dir), _toward_left_posterior_inferior(col_dir),
                       spacing, locations, float(norm) * unit, interval, source)


def nifti_geometry(image, layout: NiftiLayout, index: int) -> dict:
    """The slice's place in the scanner, for maps written back over the input (``pipeline.nifti_maps``):
    the image's own affine, voxel grid and space unit, and, as DICOM would give them (LPS), the
    direction cosines of the displayed image's columns then rows and the position (mm) of its first pixel."""
    affine = np.asarray(image.affine, dtype=float)
    space, _ = image.header.get_xyzt_units()
    unit = SPACE_UNITS_MM.get(space, 1.0)
    to_lps = np.array([-1.0, -1.0, 1.0])
    across = affine[:3, 0] * (-1.0 if layout.flip_cols else 1.0) * to_lps  # displayed column index: voxel axis i
    down = affine[:3, 1] * (-1.0 if layout.flip_rows else 1.0) * to_lps    # displayed row index: voxel axis j
    first = np.array([layout.shape[0] - 1 if layout.flip_cols else 0, layout.shape[1] - 1 if layout.flip_rows else 0,
                      index, 1.0])
    position = (affine @ first)[:3] * to_lps * unit
    return {"orientation": [float(v) for v in np.concatenate([across / np.linalg.norm(across),
                                                              down / np.linalg.norm(down)])],
            "position": [float(v) for v in position],
            "nifti_affine": affine.tolist(), "nifti_space_unit": space, "nifti_shape": list(layout.shape[:2]),
            "flip_rows": layout.flip_rows, "flip_cols": layout.flip_cols}


def _open_nifti(path: Path):
    import nibabel as nib

    try:
        return nib.load(str(path))
    except Exception as error:  # nibabel raises several kinds for a corrupt or foreign file
        raise StudyError(f"{path} cannot be read as NIfTI ({type(error).__name__}: {error}); replace the file") from error


def load_nifti(path: Path, *, slice_index=None, slice_location_mm=None, venc=None, series=None,
               frame_interval_s=None) -> ImageSequence:
    """A NIfTI cine as an ImageSequence (magnitude only), as the module docstring says."""
    image = _open_nifti(path)
    layout = nifti_layout(image, path, frame_interval_s)
    found = [f"--{name} is ignored for NIfTI input" for name, value in (("venc", venc), ("series", series)) if value is not None]
    if layout.interval_source != "--frame-interval" and frame_interval_s is not None:
        found.append(f"--frame-interval is ignored: the header gives {layout.interval_source}")
    choice = choose_slice({NIFTI_BASIS: list(layout.locations_mm)}, slice_index, slice_location_mm, str(path),
                          thickness_mm=layout.slice_step_mm)
    index = choice.index
    found = ([choice.note] if choice.note else []) + found
    if layout.frames < 2:
        raise StudyError(f"{path}: the time axis holds {layout.frames} frame; a cine needs at least 2")
    data = np.asarray(image.dataobj, dtype=np.float64).reshape(layout.shape if len(layout.shape) == 4
                                                               else layout.shape[:2] + (1, layout.shape[2]))
    if not np.all(np.isfinite(data[:, :, index])):
        raise StudyError(f"{path}: {slice_label(index, layout.slices)} holds NaN or infinite values; frames must be finite")
    frames = np.stack([layout.frame(data, index, t) for t in range(layout.frames)])
    names = [f"{path} (slice {index}, frame {t})" for t in range(layout.frames)]
    magnitude = _normalised(frames, names)
    slice_info = {"format": "nifti", "file": str(path), "index": index, "count": layout.slices,
                  "chosen_by": choice.chosen_by, "matched_basis": choice.matched_basis, "position_basis": NIFTI_BASIS,
                  "location_mm": layout.locations_mm[index], "axes": layout.axes, "frame_interval": layout.interval_source,
                  **nifti_geometry(image, layout, index)}
    return ImageSequence(
        magnitude=magnitude, velocity=None, spacing_mm=layout.spacing_mm, times=layout.interval_s * np.arange(layout.frames),
        pressure_kpa=None, infarct_mask=None, myocardium_mask=None, source=str(path.resolve()),
        warnings=tuple(found), slice_info=slice_info,
    )


# --------------------------------------------------------------------------- dispatch


def scanner_kind(path: Path) -> str | None:
    """'nifti' or 'dicom' when ``path`` (no meta.json) is scanner output, else None."""
    if find_nifti(path) is not None:
        return "nifti"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for file in candidate_files(path):
            if _read_header(file)[0] is not None:
                return "dicom"
    return None


def unread_files(path: Path) -> str:
    """What ``path`` holds and why none of it is read as DICOM: its one file's reason, or (a folder) the
    files counted by kind with one example each, e.g. 'found 12 files: 10 .jpg (e.g. a.jpg: ...), ...'."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if path.is_file():
            return f"{path.name}: {_read_header(path)[2]}"
        kinds: dict = {}  # kind -> [count, example file, its reason]
        files = candidate_files(path)
        for file in files:
            _, kind, why = _read_header(file)
            kinds.setdefault(kind, [0, file.relative_to(path), why])[0] += 1
    if not files:
        return "found no files (hidden files and folders are skipped)"
    ordered = sorted(kinds.items(), key=lambda item: -item[1][0])
    return (f"found {len(files)} file{'s' if len(files) != 1 else ''}: "
            + ", ".join(f"{count} {kind} (e.g. {example}: {why})" for kind, (count, example, why) in ordered))


def no_study_error(path: Path) -> StudyError:
    """The error for input that is neither a study folder, nor DICOM images, nor NIfTI: what was found and why."""
    if path.is_file():
        return StudyError(f"{path} is not a study folder (a folder with meta.json and magnitude/), a DICOM image or a "
                          f"NIfTI (.nii, .nii.gz) file: {unread_files(path)}")
    return StudyError(f"{path} is not a study folder (it has no meta.json) and holds no DICOM image or NIfTI (.nii, "
                      f".nii.gz) file: {unread_files(path)}")


def load_scanner_study(path: Path, kind: str, options: dict) -> ImageSequence:
    """Read scanner output of ``kind`` with the load settings ``options`` (pipeline.load.LOAD_OPTIONS)."""
    if options.get("slice") is not None and options.get("slice_location_mm") is not None:
        raise ValueError("give --slice or --slice-location, not both")
    arguments = dict(slice_index=options.get("slice"), slice_location_mm=options.get("slice_location_mm"),
                     venc=options.get("venc"), series=options.get("series"),
                     frame_interval_s=options.get("frame_interval_s"))
    if kind == "nifti":
        return load_nifti(find_nifti(path), **arguments)
    return load_dicom(path, **arguments)


def count_slices(path, *, series: str | None = None) -> int:
    """How many slices ``slice`` can choose from in ``path``: 1 for a study folder, else the sorted stack's length.

    For a batch over every slice (``--slice K`` for K in range(count)). Raises like ``load_study``.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    kind = None if path.is_dir() and (path / "meta.json").exists() else scanner_kind(path)
    if kind == "nifti":
        image = _open_nifti(find_nifti(path))
        return int(image.shape[2]) if len(image.shape) >= 4 else 1
    if kind == "dicom":
        images, _ = scan_dicom(path)
        return len(choose_magnitude(image_sets(images), series).slices)
    return 1


# --------------------------------------------------------------------------- inspect-study


def _range(values, unit: str, digits: int = 1) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    low, high = min(values), max(values)
    return f"{low:.{digits}f} {unit}" if math.isclose(low, high) else f"{low:.{digits}f}-{high:.{digits}f} {unit}"


def _spread(basis: str, positions: list) -> str:
    """Where the slices of a stack lie on one basis, first to last in ``--slice`` order."""
    n = len(positions)
    if n == 1:
        return f"slice 0: {basis} {positions[0]:.2f} mm"
    return (f"slices 0..{n - 1}: {basis} {positions[0]:.2f} .. {positions[-1]:.2f} mm, "
            f"step {np.median(np.diff(positions)):.2f} mm")


def series_table(sets: list[ImageSet], venc: float | None = None) -> str:
    """One block of lines per image set: what ``elastomap inspect-study`` prints for a DICOM folder."""
    lines = []
    for s in sets:
        first = s.first
        number = first.series_number if first.series_number is not None else "-"
        description = first.description or "(no description)"
        lines.append(f"  series {number}  uid {short_uid(first.series_uid)}  {description!r}  {first.modality or '-'}  "
                     f"{first.manufacturer or '-'}")
        spacing = f"{first.spacing_mm[0]:.3f} x {first.spacing_mm[1]:.3f} mm" if first.spacing_mm else "no PixelSpacing"
        phases = [len(sl.images) for sl in s.slices]
        phase_text = str(phases[0]) if len(set(phases)) == 1 else f"{min(phases)}-{max(phases)}"
        lines.append(f"    {first.kind}, {first.shape[0]} x {first.shape[1]} px, spacing {spacing}, "
                     f"{len(s.slices)} slice{'s' if len(s.slices) != 1 else ''} x {phase_text} phases, "
                     f"trigger {_range([im.trigger_ms for im in s.images], 'ms')}")
        if first.kind == "phase":
            e = first.encoding
            if e.through_plane:
                direction = "through-plane"
            elif e.direction is not None:
                direction = f"direction {np.round(e.direction, 3).tolist()} (LPS)"
            else:
                direction = "direction unknown"
            if e.venc_mm_s is not None:
                venc_text = f"venc {e.venc_mm_s:g} mm/s from {e.venc_source}"
            elif venc is not None:
                venc_text = f"venc {venc:g} mm/s from --venc"
            else:
                venc_text = "venc unknown (pass --venc MM_S)"
            values = "phase-encoded values" if e.values == "phase" else f"values in {e.values}"
            lines.append(f"    phase contrast: {direction}, {venc_text}, {values}")
        for basis, positions in dicom_bases(s).items():
            if None not in positions:
                lines.append(f"    {_spread(basis, positions)}")
        if s.problem:
            lines.append(f"    cannot be read as a cine: {s.problem}")
    return "\n".join(lines)


def inspect_study(path, *, venc: float | None = None) -> str:
    """What a study folder, DICOM folder or NIfTI file holds and what ``elastomap run`` would read from it."""
    from elastomap.pipeline.study import read_study_folder

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if path.is_dir() and (path / "meta.json").exists():
        seq = read_study_folder(path)
        T = len(seq.times)
        lines = [f"study folder {path}: {T} frames of {seq.magnitude.shape[1]} x {seq.magnitude.shape[2]} px, "
                 f"spacing {seq.spacing_mm[0]:g} x {seq.spacing_mm[1]:g} mm, frame interval {seq.times[1]:g} s",
                 f"  velocity: {'yes' if seq.velocity is not None else 'no'}"
                 + (f" (phase-encoded, VENC {seq.venc_mm_s:g} mm/s)" if seq.venc_mm_s else ""),
                 f"  pressure: {'yes' if seq.pressure_kpa is not None else 'no (relative stiffness only)'}",
                 f"  infarct mask: {'yes' if seq.infarct_mask is not None else 'no'}, myocardium mask: "
                 f"{'yes' if seq.myocardium_mask is not None else 'no'}"]
        return "\n".join(lines)
    kind = scanner_kind(path)
    if kind is None:
        raise no_study_error(path)
    if kind == "nifti":
        file = find_nifti(path)
        image = _open_nifti(file)
        layout = nifti_layout(image, file, None) if _has_time(image) else None
        lines = [f"NIfTI file {file}: shape {tuple(image.shape)}, {image.get_data_dtype()}, voxel axes (i, j"
                 f"{', k' if len(image.shape) == 4 else ''}, t)"]
        if layout is None:
            lines.append("  no time step in the header: run needs --frame-interval S")
            layout = nifti_layout(image, file, 1.0)
        else:
            lines.append(f"  frame interval {layout.interval_s:g} s ({layout.interval_source})")
        lines += [f"  {layout.axes}",
                  f"  spacing (row, col) {layout.spacing_mm[0]:.3f} x {layout.spacing_mm[1]:.3f} mm, "
                  f"{layout.slices} slice{'s' if layout.slices != 1 else ''} x {layout.frames} frames",
                  f"  {_spread(NIFTI_BASIS, list(layout.locations_mm))}",
                  f"  default: {slice_label(layout.slices // 2, layout.slices)}, the middle one; magnitude only "
                  f"(no velocity, no pressure)"]
        return "\n".join(lines)
    images, skipped = scan_dicom(path)
    sets = image_sets(images)
    files = len({im.path for im in images})
    uids = len({im.series_uid for im in images})
    lines = [f"DICOM folder {path}: {len(images)} images in {files} files ({skipped} other files skipped), "
             f"{uids} series", series_table(sets, venc)]
    try:
        sequence = load_dicom(path, venc=venc)
    except StudyError as error:
        lines.append(f"  default: none ({str(error).splitlines()[0].rstrip(':')})")
    else:
        info = sequence.slice_info
        located = f", {info['position_basis']} {info['location_mm']:.2f} mm" if info["location_mm"] is not None else ""
        tag = info["slice_location_tag"]
        tagged = f", {TAG_BASIS} {tag:.2f} mm" if tag is not None and info["position_basis"] != TAG_BASIS else ""
        lines.append(f"  default: series {info['series_number']}, {slice_label(info['index'], info['count'])}, the middle "
                     f"one{located}{tagged}, {len(sequence.times)} phases, frame interval {1000 * sequence.times[1]:.2f} ms, "
                     f"velocity {'yes' if sequence.velocity is not None else 'no'}")
        if tagged and abs(tag - info["location_mm"]) > POSITION_TOL_MM:
            lines.append("  SliceLocation is the scanner's own coordinate, not the position along the normal (row x column "
                         "direction of ImageOrientationPatient, dot ImagePositionPatient): --slice-location MM takes "
                         "either, --slice K the 0-based index")
        lines += [f"  warning: {w}" for w in sequence.warnings]
    return "\n".join(lines)


def _has_time(image) -> bool:
    _, time = image.header.get_xyzt_units()
    pixdim = image.header["pixdim"]
    return time in TIME_UNITS_S and (pixdim[4] if len(image.shape) == 4 else pixdim[3]) > 0

