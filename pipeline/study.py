"""Reading a study folder (SPEC section 4) into arrays: the ``load`` stage.

Every way a study folder can be wrong is a :class:`StudyError` (or ``FileNotFoundError`` for a
missing folder) whose message names the file, says what is wrong and what to change. Nothing
is written anywhere.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from elastomap.pipeline.sequence import ImageSequence, StudyError, check_velocity_not_wrapped
from elastomap.stages.velocity_encoding import decode_velocity_png

FRAME_SUFFIXES = (".png", ".tif", ".tiff", ".npy")
# The reader for each image suffix, so a corrupt file fails in its own decoder instead of every plugin.
IMAGE_PLUGINS = {".png": "pillow", ".tif": "tifffile", ".tiff": "tifffile"}
IMAGE_FULL_SCALE = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}


@dataclass(frozen=True)
class FrameStack:
    """The frames of one study subfolder: (T, H, W) float64, their files, and how they were stored."""

    frames: np.ndarray
    files: list
    raw: bool
    full_scale: float | None


# --------------------------------------------------------------------------- meta.json


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _positive_number(meta_path: Path, key: str, value, meaning: str) -> float:
    if not _is_number(value) or not math.isfinite(value) or value <= 0:
        raise StudyError(f"{meta_path}: {key} must be a positive finite number ({meaning}), got {value!r}")
    return float(value)


def read_meta(meta_path: Path) -> dict:
    """The parsed meta.json object; raises naming the line and column of a syntax error."""
    if not meta_path.is_file():
        if meta_path.exists():
            raise StudyError(f"{meta_path} is not a file; meta.json must be a JSON text file")
        raise FileNotFoundError(
            f"{meta_path} does not exist; every study needs a meta.json with pixel_spacing_mm and "
            f"frame_interval_s (SPEC section 4); DICOM and NIfTI input is read without one, but this folder holds "
            f"neither DICOM images nor a .nii / .nii.gz file"
        )
    try:
        text = meta_path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as error:
        raise StudyError(f"{meta_path} is not UTF-8 text ({error}); save it as plain UTF-8 JSON") from error
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as error:
        raise StudyError(
            f"{meta_path} is not valid JSON: {error.msg} at line {error.lineno}, column {error.colno}; "
            f"fix the syntax there"
        ) from error
    if not isinstance(meta, dict):
        raise StudyError(
            f"{meta_path} holds a JSON {type(meta).__name__}, not an object; write "
            f'{{"pixel_spacing_mm": [row, col], "frame_interval_s": dt, ...}}'
        )
    return meta


def check_meta(meta: dict, meta_path: Path) -> tuple[tuple, float, float | None]:
    """Spacing (row, col) mm, frame interval s and VENC mm/s (or None) from a meta.json object."""
    missing = [key for key in ("pixel_spacing_mm", "frame_interval_s") if key not in meta]
    if missing:
        raise StudyError(
            f"{meta_path} lacks the required key{'s' if len(missing) > 1 else ''} "
            f"{', '.join(repr(k) for k in missing)}; add pixel_spacing_mm [row, col] in mm and "
            f"frame_interval_s in s (SPEC section 4)"
        )
    spacing = meta["pixel_spacing_mm"]
    if (not isinstance(spacing, list) or len(spacing) != 2
            or not all(_is_number(s) and math.isfinite(s) and s > 0 for s in spacing)):
        hint = f"; write [{spacing!r}, {spacing!r}]" if _is_number(spacing) and spacing > 0 else ""
        raise StudyError(
            f"{meta_path}: pixel_spacing_mm must be two positive numbers [row, col] in mm, got {spacing!r}{hint}"
        )
    interval = _positive_number(meta_path, "frame_interval_s", meta["frame_interval_s"], "seconds between frames")
    venc = None
    if meta.get("venc_mm_s") is not None:
        venc = _positive_number(meta_path, "venc_mm_s", meta["venc_mm_s"], "the velocity encoding in mm/s")
    reference = meta.get("reference_frame", 0)
    if not _is_number(reference) or not math.isfinite(reference) or reference != int(reference) or reference < 0:
        raise StudyError(f"{meta_path}: reference_frame must be a frame index (an integer >= 0), got {reference!r}")
    if reference != 0:
        raise StudyError(
            f"{meta_path}: reference_frame other than 0 is not supported yet: reorder the frames so the "
            f"reference comes first"
        )
    pressure = meta.get("pressure_kpa")
    if pressure is not None:
        if not isinstance(pressure, list):
            raise StudyError(f"{meta_path}: pressure_kpa must be a list of numbers (kPa, one per frame), got {pressure!r}")
        for t, value in enumerate(pressure):
            if not _is_number(value) or not math.isfinite(value):
                raise StudyError(
                    f"{meta_path}: pressure_kpa[{t}] is {value!r}; every value must be a finite number in kPa"
                )
    return (float(spacing[0]), float(spacing[1])), interval, venc


def check_cycle_keys(meta: dict, meta_path: Path, frames: int) -> dict:
    """meta.json's ``phase`` ("filling" or "cycle"), ``ed_frame`` and ``es_frame`` (frame indices), checked;
    absent keys are None."""
    phase = meta.get("phase")
    if phase is not None and phase not in ("filling", "cycle"):
        raise StudyError(f'{meta_path}: phase must be "filling" (passive filling only) or "cycle" (a sequence that '
                         f'holds a systole), got {phase!r}')
    cycle = {"phase": phase}
    for key in ("ed_frame", "es_frame"):
        value = meta.get(key)
        if value is not None and (not _is_number(value) or value != int(value) or not 0 <= value < frames):
            raise StudyError(f"{meta_path}: {key} must be a frame index from 0 to {frames - 1}, got {value!r}")
        cycle[key] = None if value is None else int(value)
    return cycle


# --------------------------------------------------------------------------- frames


def frame_files(folder: Path) -> list[Path]:
    """The frame files of a subfolder in frame order (sorted names); hidden files are skipped."""
    entries = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    files = [p for p in entries if p.suffix.lower() in FRAME_SUFFIXES]
    if not files:
        others = f" (it holds {len(entries)} other file{'s' if len(entries) != 1 else ''}, e.g. {entries[0].name})" if entries else ""
        raise StudyError(f"{folder} holds no frames{others}; put one PNG, TIFF or .npy file per frame there")
    return files


def read_frame(path: Path) -> np.ndarray:
    """One frame file as stored: a 2-D array of real numbers."""
    raw = path.suffix.lower() == ".npy"
    try:
        if raw:
            with open(path, "rb") as handle:
                image = np.lib.format.read_array(handle, allow_pickle=False)
        else:
            image = iio.imread(path, plugin=IMAGE_PLUGINS[path.suffix.lower()])
    except Exception as error:  # any decoder failure means the same thing: this file is not a frame
        kind = ".npy array" if raw else "image"
        raise StudyError(
            f"{path} cannot be read as an {kind} ({type(error).__name__}: {error}); the file is corrupt or "
            f"not what its name says: replace or remove it"
        ) from error
    if image.dtype.kind not in "biuf":
        raise StudyError(f"{path} holds {image.dtype} values; frames must be real numbers")
    if image.ndim == 3 and not raw and image.shape[-1] in (2, 3, 4):
        raise StudyError(
            f"{path} is a colour image (shape {image.shape}); frames must be single-channel grey: save it "
            f"as an 8- or 16-bit grey image"
        )
    if image.ndim != 2:
        raise StudyError(f"{path} holds an array of shape {image.shape}; each frame file must hold one 2-D image (rows, cols)")
    return image


def read_frames(folder: Path, *, image_dtypes=None) -> FrameStack:
    """All frames of a subfolder, checked to be of one kind, one bit depth, one shape and finite.

    ``image_dtypes``, when given, are the only image dtypes accepted (velocity needs a known full scale).
    """
    files = frame_files(folder)
    first = files[0]
    raw = first.suffix.lower() == ".npy"
    frames = []
    for path in files:
        if (path.suffix.lower() == ".npy") != raw:
            raise StudyError(f"{folder} mixes .npy and image frames ({first.name}, {path.name}); use one kind")
        image = read_frame(path)
        if frames and image.shape != frames[0].shape:
            raise StudyError(
                f"frames in {folder} have different shapes: {path.name} is {image.shape}, {first.name} is "
                f"{frames[0].shape}; all frames must be one shape"
            )
        if not raw:
            if image_dtypes is not None and image.dtype not in image_dtypes:
                raise StudyError(
                    f"{path} is a {image.dtype} image; velocity images must be 8- or 16-bit unsigned grey "
                    f"(0 = -VENC, full scale = +VENC), or supply .npy velocity in mm/s"
                )
            if frames and image.dtype != frames[0].dtype:
                raise StudyError(
                    f"{path} is {image.dtype} but {first.name} is {frames[0].dtype}; all frames of {folder.name}/ "
                    f"must have one bit depth"
                )
        bad = int(image.size - np.count_nonzero(np.isfinite(image)))
        if bad:
            raise StudyError(
                f"{path} holds {bad} NaN or infinite value{'s' if bad > 1 else ''} (of {image.size}); frames "
                f"must be finite: replace them (e.g. by 0 outside the tissue)"
            )
        frames.append(image)
    full_scale = None if raw else IMAGE_FULL_SCALE.get(frames[0].dtype)
    return FrameStack(np.stack(frames).astype(np.float64), files, raw, full_scale)


def read_mask(path: Path, shape, *, nonempty: bool = False) -> np.ndarray | None:
    """A mask image on the image grid (nonzero = inside) or None when the file is absent."""
    if not path.exists():
        return None
    try:
        mask = iio.imread(path, plugin=IMAGE_PLUGINS[".png"])
    except Exception as error:  # any decoder failure: the mask file is unusable
        raise StudyError(
            f"{path} cannot be read as an image ({type(error).__name__}: {error}); replace or remove it"
        ) from error
    mask = mask[..., 0] if mask.ndim == 3 else mask
    if mask.shape != tuple(shape):
        raise StudyError(
            f"{path} has shape {mask.shape} but the frames are {tuple(shape)}: masks must be on the image grid"
        )
    mask = mask > 0
    if nonempty and not mask.any():
        raise StudyError(f"{path} is empty (no nonzero pixel); mark the reference-frame wall nonzero, or remove the file")
    return mask


# --------------------------------------------------------------------------- velocity


def read_velocity(path: Path, magnitude: FrameStack, venc: float | None, meta_path: Path) -> tuple[np.ndarray | None, bool]:
    """Velocity (T, 2, H, W) mm/s or None, and whether it is phase-encoded images."""
    folders = [path / "velocity_x", path / "velocity_y"]
    present = [f.is_dir() for f in folders]
    if not any(present):
        return None, False
    if not all(present):
        have, lack = (folders[0], folders[1]) if present[0] else (folders[1], folders[0])
        raise StudyError(
            f"{have} exists but {lack} does not; phase-contrast input needs both velocity_x/ and velocity_y/ "
            f"(or neither, for magnitude-only tracking)"
        )
    files = [frame_files(f) for f in folders]
    kinds = [fs[0].suffix.lower() == ".npy" for fs in files]
    if kinds[0] != kinds[1]:
        raise StudyError(
            f"{folders[0]} and {folders[1]} hold different kinds of frames ({files[0][0].name}, "
            f"{files[1][0].name}); use .npy (mm/s) or images (phase-encoded) for both"
        )
    encoded = not kinds[0]
    if encoded and venc is None:
        raise StudyError(
            f"{meta_path} lacks venc_mm_s, which image-encoded velocity needs (0 = -VENC, full scale = +VENC); "
            f"add the scan's VENC in mm/s"
        )
    T = len(magnitude.files)
    parts = []
    for folder, listed in zip(folders, files):
        if len(listed) != T:
            raise StudyError(
                f"{folder} holds {len(listed)} frames but {path / 'magnitude'} holds {T}; every folder needs one "
                f"frame per time point"
            )
        stack = read_frames(folder, image_dtypes=tuple(IMAGE_FULL_SCALE))
        if stack.frames.shape[1:] != magnitude.frames.shape[1:]:
            raise StudyError(
                f"frames in {folder} are {stack.frames.shape[1:]} but the magnitude frames are "
                f"{magnitude.frames.shape[1:]}; velocity must be on the magnitude's image grid"
            )
        frames = stack.frames
        if encoded:
            frames = decode_velocity_png(frames, venc, full_scale=stack.full_scale)
        parts.append(frames)
    return np.stack(parts, axis=1), encoded


# --------------------------------------------------------------------------- the study


def read_study_folder(path: Path) -> ImageSequence:
    """A study folder (SPEC section 4) as an ImageSequence; raises with what to fix."""
    meta_path = path / "meta.json"
    meta = read_meta(meta_path)
    spacing, interval, venc = check_meta(meta, meta_path)
    magnitude_dir = path / "magnitude"
    if not magnitude_dir.is_dir():
        if magnitude_dir.exists():
            raise StudyError(f"{magnitude_dir} is a file; magnitude/ must be a folder with one image per frame")
        raise FileNotFoundError(f"{path} has no magnitude/ folder; put one image (PNG, TIFF or .npy) per frame there")
    magnitude = read_frames(magnitude_dir)
    T = len(magnitude.files)
    if T < 2:
        raise StudyError(f"{magnitude_dir} holds {T} frame; at least 2 are needed")
    for t, (frame, file) in enumerate(zip(magnitude.frames, magnitude.files)):
        if np.ptp(frame) == 0:
            raise StudyError(f"magnitude frame {t} ({file}) is empty or constant (every pixel {frame.flat[0]:g})")
    velocity, encoded = read_velocity(path, magnitude, venc, meta_path)
    pressure = meta.get("pressure_kpa")
    if pressure is not None and len(pressure) != T:
        raise StudyError(f"{meta_path}: pressure_kpa has {len(pressure)} values for {T} frames; give one per frame")
    cycle = check_cycle_keys(meta, meta_path, T)
    shape = magnitude.frames.shape[1:]
    infarct_mask = read_mask(path / "infarct_mask.png", shape)
    myocardium_mask = read_mask(path / "myocardium_mask.png", shape, nonempty=True)
    if encoded:
        check_velocity_not_wrapped(velocity, magnitude.frames, venc,
                                   where=f"{path / 'velocity_x'} and {path / 'velocity_y'}")
    peak = np.percentile(magnitude.frames, 99.5)
    if not peak > 0:  # mostly-zero frames: normalise by the brightest pixel instead
        peak = np.abs(magnitude.frames).max()
    return ImageSequence(
        magnitude=(magnitude.frames / peak).astype(np.float32),
        velocity=None if velocity is None else velocity.astype(np.float32),
        spacing_mm=spacing,
        times=interval * np.arange(T),
        pressure_kpa=None if pressure is None else np.asarray(pressure, dtype=np.float64),
        infarct_mask=infarct_mask,
        myocardium_mask=myocardium_mask,
        source=str(path.resolve()),
        venc_mm_s=venc if encoded else None,
        cycle=cycle,
    )
