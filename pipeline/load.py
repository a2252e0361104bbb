"""The ``load`` stage's entry: a study folder, a DICOM folder or a NIfTI cine into an ``ImageSequence``."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from elastomap.pipeline.scanner import load_scanner_study, no_study_error, scanner_kind
from elastomap.pipeline.sequence import ImageSequence
from elastomap.pipeline.study import read_study_folder

# The settings of the load stage (pipeline/config.py RUN_DEFAULTS): they choose what is read from
# scanner input (DICOM, NIfTI) and are ignored, with a warning, for a study folder.
LOAD_OPTIONS = ("slice", "slice_location_mm", "venc", "series", "frame_interval_s", "infarct_mask")


def load_study(path: str | Path, **options) -> ImageSequence:
    """Read a study: a study folder (SPEC section 4), a DICOM folder or a NIfTI cine (pipeline/scanner.py).

    A folder with a meta.json is a study folder; otherwise a ``.nii`` / ``.nii.gz`` file or a folder
    holding one is NIfTI, and a folder (or file) of DICOM images is DICOM. ``options`` are the load
    settings ``LOAD_OPTIONS`` (None: not given): ``slice`` (index into the sorted stack),
    ``slice_location_mm``, ``venc`` (mm/s, where the headers lack it), ``series`` (SeriesInstanceUID or
    SeriesNumber), ``frame_interval_s`` (where the input lacks it) and ``infarct_mask`` (a NIfTI label
    volume in the scanner's coordinates, read onto the slice: ``pipeline.infarct_masks``).

    Raises
    ------
    FileNotFoundError
        The folder, its meta.json or its magnitude/ folder does not exist.
    StudyError
        Anything else wrong: the message names the file.
    """
    unknown = sorted(set(options) - set(LOAD_OPTIONS))
    if unknown:
        raise TypeError(f"load_study() got unknown options {unknown}; the load options are {', '.join(LOAD_OPTIONS)}")
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"study folder {path} does not exist")
    if not (path / "meta.json").exists():
        kind = scanner_kind(path)
        if kind is not None:
            return with_infarct_mask(load_scanner_study(path, kind, options), options.get("infarct_mask"))
        if not (path / "magnitude").is_dir():  # with magnitude/ it is a study folder lacking meta.json: read_meta says so
            raise no_study_error(path)
    sequence = read_study_folder(path)
    given = [name for name in LOAD_OPTIONS if options.get(name) is not None]
    if given:
        note = (f"{', '.join(given)} {'is' if len(given) == 1 else 'are'} ignored for a study folder (they choose what is "
                f"read from DICOM or NIfTI input)")
        sequence = replace(sequence, warnings=sequence.warnings + (note,))
    return sequence



def with_infarct_mask(sequence: ImageSequence, mask_path) -> ImageSequence:
    """``sequence`` with its infarct mask read from the label volume ``mask_path`` (None: unchanged)."""
    if mask_path is None:
        return sequence
    from elastomap.pipeline.infarct_masks import sample_infarct_mask  # nibabel: only with a mask

    mask, note = sample_infarct_mask(Path(mask_path), sequence.slice_info, sequence.magnitude.shape[1:],
                                     sequence.spacing_mm)
    return replace(sequence, infarct_mask=mask, warnings=sequence.warnings + (() if mask is not None else (note,)))
