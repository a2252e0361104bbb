"""Reading a study folder (SPEC section 4) into arrays: the ``load`` stage."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from stages.phantom.render import decode_velocity_png

FRAME_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


@dataclass(frozen=True)
class ImageSequence:
    """magnitude (T, H, W) float32; velocity (T, 2, H, W) float32 mm/s or None; spacing (row, col) mm;
    times (T,) s; pressure_kpa (T,) or None; masks on the image grid where the study has them;
    venc_mm_s where the velocity is phase-encoded (then it may be wrapped)."""

    magnitude: np.ndarray
    velocity: np.ndarray | None
    spacing_mm: tuple
    times: np.ndarray
    pressure_kpa: np.ndarray | None
    infarct_mask: np.ndarray | None
    myocardium_mask: np.ndarray | None
    source: str
    venc_mm_s: float | None = None


def frame_files(folder: Path) -> list[Path]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"{folder} holds no frames (PNG, TIFF or .npy)")
    return files


def read_frames(folder: Path) -> tuple[np.ndarray, bool, float | None]:
    """Frames (T, H, W) float64, whether they are raw arrays (.npy), and the image full scale."""
    files = frame_files(folder)
    frames, raw, full_scale = [], files[0].suffix.lower() == ".npy", None
    for path in files:
        if (path.suffix.lower() == ".npy") != raw:
            raise ValueError(f"{folder} mixes .npy and image frames; use one kind")
        image = np.load(path) if raw else iio.imread(path)
        if image.ndim == 3 and not raw:
            raise ValueError(f"{path} is a colour image; frames must be grey")
        if not raw:
            full_scale = 255.0 if image.dtype == np.uint8 else 65535.0
        frames.append(np.asarray(image, dtype=np.float64))
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"frames in {folder} have different shapes {sorted(shapes)}; all frames must be one shape")
    return np.stack(frames), raw, full_scale


def read_mask(path: Path, shape) -> np.ndarray | None:
    if not path.exists():
        return None
    mask = iio.imread(path)
    mask = mask[..., 0] if mask.ndim == 3 else mask
    if mask.shape != shape:
        raise ValueError(f"{path.name} has shape {mask.shape}, the frames {shape}: masks must be on the image grid")
    return mask > 0


def load_study(path: str | Path) -> ImageSequence:
    """Read a study folder; raises with what to fix when something is missing or inconsistent."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"study folder {path} does not exist")
    meta_path = path / "meta.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{path} has no meta.json (required: pixel_spacing_mm, frame_interval_s)")
    meta = json.loads(meta_path.read_text())
    for key in ("pixel_spacing_mm", "frame_interval_s"):
        if key not in meta:
            raise ValueError(f"meta.json lacks the required key {key!r}")
    spacing = tuple(float(s) for s in meta["pixel_spacing_mm"])
    if len(spacing) != 2 or min(spacing) <= 0:
        raise ValueError("meta.json pixel_spacing_mm must be two positive numbers [row, col]")
    if int(meta.get("reference_frame", 0)) != 0:
        raise ValueError("reference_frame other than 0 is not supported yet: reorder the frames so the reference comes first")
    if not (path / "magnitude").is_dir():
        raise FileNotFoundError(f"{path} has no magnitude/ folder")
    magnitude, _, _ = read_frames(path / "magnitude")
    T = len(magnitude)
    if T < 2:
        raise ValueError(f"the study has {T} frame; at least 2 are needed")
    for t, frame in enumerate(magnitude):
        if not np.isfinite(frame).all() or np.ptp(frame) == 0:
            raise ValueError(f"magnitude frame {t} is empty, constant or not finite")
    velocity = None
    if (path / "velocity_x").is_dir() or (path / "velocity_y").is_dir():
        parts = []
        for axis in ("x", "y"):
            frames, raw, full_scale = read_frames(path / f"velocity_{axis}")
            if frames.shape != magnitude.shape:
                raise ValueError(f"velocity_{axis} frames {frames.shape} do not match the magnitude frames {magnitude.shape}")
            if not raw:
                if "venc_mm_s" not in meta:
                    raise ValueError("image-encoded velocity needs venc_mm_s in meta.json")
                frames = decode_velocity_png(frames, float(meta["venc_mm_s"]), full_scale=full_scale)
            parts.append(frames)
        velocity = np.stack(parts, axis=1).astype(np.float32)
    pressure = meta.get("pressure_kpa")
    if pressure is not None and len(pressure) != T:
        raise ValueError(f"meta.json pressure_kpa has {len(pressure)} values for {T} frames")
    peak = np.percentile(magnitude, 99.5)
    return ImageSequence(
        magnitude=(magnitude / peak).astype(np.float32),
        velocity=velocity,
        spacing_mm=spacing,
        times=float(meta["frame_interval_s"]) * np.arange(T),
        pressure_kpa=None if pressure is None else np.asarray(pressure, dtype=np.float64),
        infarct_mask=read_mask(path / "infarct_mask.png", magnitude.shape[1:]),
        myocardium_mask=read_mask(path / "myocardium_mask.png", magnitude.shape[1:]),
        source=str(path.resolve()),
        venc_mm_s=float(meta["venc_mm_s"]) if "venc_mm_s" in meta else None,
    )
