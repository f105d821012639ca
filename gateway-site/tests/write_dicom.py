"""Write the DICOM fixtures for tests/dicom.rs with pydicom, an independent DICOM writer.

Usage: write_dicom.py OUT_DIR. Pixel values: frame k, pixel i (row-major) = 100 * k + i for the
16-bit run, (10 * k + i) % 256 for the 8-bit one, so the reader's frames can be checked exactly.
"""

import sys
from pathlib import Path

from pydicom.dataset import FileDataset, FileMetaDataset
from pydicom.encaps import encapsulate
from pydicom.uid import (
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    JPEGLosslessSV1,
    generate_uid,
)

XA = "1.2.840.10008.5.1.4.1.1.12.1"
CT = "1.2.840.10008.5.1.4.1.1.2"


# What identifies the patient in the fixtures (PS3.15 E.1-1, the basic de-identification
# profile's patient attributes): tests/dicom.rs checks that none of it leaves the site.
PATIENT = {
    "PatientName": "DOE^JANE^Q",
    "PatientID": "MRN-0042-7731",
    "PatientBirthDate": "19610203",
    "PatientSex": "F",
    "OtherPatientIDs": "NHS-943-476-5919",
    "PatientAddress": "12 Harbour Lane, Bergen",
    "AccessionNumber": "ACC-88-1207",
    "InstitutionName": "St Olav Stroke Unit",
    "ReferringPhysicianName": "SMITH^ANNA",
}


def write(path, sop, ts, frames, rows, cols, bits_allocated, bits_stored, photometric,
          pixels, window=None):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ts
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = sop
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "XA" if sop == XA else "CT"
    for name, value in PATIENT.items():
        setattr(ds, name, value)
    ds.Rows = rows
    ds.Columns = cols
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = photometric
    ds.BitsAllocated = bits_allocated
    ds.BitsStored = bits_stored
    ds.HighBit = bits_stored - 1
    ds.PixelRepresentation = 0
    if frames is not None:
        ds.NumberOfFrames = frames
    if window is not None:
        ds.WindowCenter, ds.WindowWidth = window
    ds.PixelData = pixels
    if ts == JPEGLosslessSV1:
        ds["PixelData"].VR = "OB"
        ds["PixelData"].is_undefined_length = True
    ds.save_as(str(path), enforce_file_format=True)


def main():
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    rows, cols = 4, 8
    n = rows * cols
    run16 = b"".join((100 * k + i).to_bytes(2, "little") for k in range(3) for i in range(n))
    write(out / "xa16.dcm", XA, ExplicitVRLittleEndian, 3, rows, cols, 16, 12, "MONOCHROME2",
          run16, window=(2000, 3000))
    run8 = bytes((10 * k + i) % 256 for k in range(2) for i in range(n))
    write(out / "xa8_mono1.dcm", XA, ImplicitVRLittleEndian, 2, rows, cols, 8, 8,
          "MONOCHROME1", run8)
    write(out / "ct.dcm", CT, ExplicitVRLittleEndian, None, rows, cols, 16, 12, "MONOCHROME2",
          run16[: 2 * n])
    write(out / "xa_single.dcm", XA, ExplicitVRLittleEndian, 1, rows, cols, 16, 12,
          "MONOCHROME2", run16[: 2 * n])
    fake_jpeg = b"\xff\xd8" + b"\0" * 30 + b"\xff\xd9"
    write(out / "xa_jpeg.dcm", XA, JPEGLosslessSV1, 2, rows, cols, 16, 12, "MONOCHROME2",
          encapsulate([fake_jpeg, fake_jpeg]))
    (out / "not-dicom.dcm").write_bytes(b"this is not a DICOM file at all" * 10)


if __name__ == "__main__":
    main()
