"""Phantom cines as scanner data: a short-axis stack written as DICOM MR images, one file per slice and frame,
a magnitude series and, for phase contrast, one phase series per in-plane velocity component.

The phase images carry the standard attributes the loader reads (``pipeline.scanner``): ImageType ``P``, the
MRVelocityEncodingSequence's VelocityEncodingDirection (the image axis it encodes, in patient LPS) and
VelocityEncodingMaximumValue (cm/s), and a RealWorldValueMappingSequence in mm/s, so that stored values map
to velocity exactly (12-bit, a step of 2 VENC / 4095). The geometry is ImageOrientationPatient and
ImagePositionPatient per slice (LPS mm, DICOM's own convention).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

PHASE_BITS = 12
MAGNITUDE_BITS = 16


def _dataset(path: Path, pixels: np.ndarray, *, series_uid: str, series_number: int, description: str,
             instance: int, trigger_ms: float, orientation, position, spacing_mm: float, thickness_mm: float,
             image_type: tuple, bits: int, study_uid: str, frame_of_reference: str):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, MRImageStorage, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = MRImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID = MRImageStorage, meta.MediaStorageSOPInstanceUID
    ds.Modality, ds.Manufacturer = "MR", "elastomap phantom"
    ds.PatientName, ds.PatientID = "Phantom^Stack", "elastomap-phantom"
    ds.StudyInstanceUID, ds.FrameOfReferenceUID = study_uid, frame_of_reference
    ds.SeriesInstanceUID, ds.SeriesNumber, ds.SeriesDescription = series_uid, series_number, description
    ds.InstanceNumber = instance
    ds.ImageType = list(image_type)
    ds.TriggerTime = float(trigger_ms)
    ds.ImageOrientationPatient = [float(v) for v in orientation]
    ds.ImagePositionPatient = [float(v) for v in position]
    ds.SliceThickness = float(thickness_mm)
    ds.PixelSpacing = [float(spacing_mm), float(spacing_mm)]
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, bits, bits - 1, 0
    ds.PixelData = np.ascontiguousarray(pixels, dtype="<u2").tobytes()
    return ds


def write_cine_stack(folder: Path, magnitude: np.ndarray, *, spacing_mm: float, frame_interval_s: float,
                     positions_lps: np.ndarray, orientation=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0), thickness_mm: float = 8.0,
                     velocity: np.ndarray | None = None, venc_mm_s: float | None = None) -> int:
    """Write the cine stack ``magnitude`` (Z, T, H, W) (and ``velocity`` (Z, T, 2, H, W) in mm/s along the
    image's columns and rows, with ``venc_mm_s``) into ``folder``; slice z's first pixel at
    ``positions_lps[z]`` (Z, 3). Returns the number of files written."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence
    from pydicom.uid import generate_uid

    folder.mkdir(parents=True, exist_ok=True)
    Z, T = magnitude.shape[:2]
    study_uid, frame_of_reference = generate_uid(), generate_uid()
    common = dict(orientation=orientation, spacing_mm=spacing_mm, thickness_mm=thickness_mm, study_uid=study_uid,
                  frame_of_reference=frame_of_reference)
    peak = float(magnitude.max()) or 1.0
    stored = np.clip(np.rint(magnitude / peak * (2**MAGNITUDE_BITS - 1)), 0, 2**MAGNITUDE_BITS - 1)
    series = [("magnitude", generate_uid(), 1, ("ORIGINAL", "PRIMARY", "M", "ND"), MAGNITUDE_BITS, None)]
    o = np.asarray(orientation, dtype=np.float64)
    if velocity is not None:
        if venc_mm_s is None or not venc_mm_s > 0:
            raise ValueError("phase-contrast DICOM needs a positive venc_mm_s")
        for component, name in ((0, "columns"), (1, "rows")):
            series.append((f"velocity along the {name}", generate_uid(), 2 + component, ("ORIGINAL", "PRIMARY", "P", "ND"),
                           PHASE_BITS, (component, o[3 * component:3 * component + 3])))
    count = 0
    for description, uid, number, image_type, bits, encoding in series:
        for z in range(Z):
            for t in range(T):
                if encoding is None:
                    pixels = stored[z, t]
                else:
                    step = 2 * venc_mm_s / (2**bits - 1)
                    pixels = np.clip(np.rint((velocity[z, t, encoding[0]] + venc_mm_s) / step), 0, 2**bits - 1)
                path = folder / f"s{number:02d}_z{z:02d}_t{t:03d}.dcm"
                ds = _dataset(path, pixels, series_uid=uid, series_number=number, description=description,
                              instance=1 + t + T * z, trigger_ms=1000.0 * frame_interval_s * t,
                              position=positions_lps[z], image_type=image_type, bits=bits, **common)
                if encoding is not None:
                    velocity_encoding = Dataset()
                    velocity_encoding.VelocityEncodingDirection = [float(v) for v in encoding[1]]
                    velocity_encoding.VelocityEncodingMaximumValue = venc_mm_s / 10.0  # cm/s
                    ds.MRVelocityEncodingSequence = Sequence([velocity_encoding])
                    units = Dataset()
                    units.CodeValue, units.CodingSchemeDesignator, units.CodeMeaning = "mm/s", "UCUM", "mm/s"
                    mapping = Dataset()
                    mapping.RealWorldValueSlope, mapping.RealWorldValueIntercept = step, -venc_mm_s
                    mapping.MeasurementUnitsCodeSequence = Sequence([units])
                    ds.RealWorldValueMappingSequence = Sequence([mapping])
                ds.save_as(path, enforce_file_format=True)
                count += 1
    return count
