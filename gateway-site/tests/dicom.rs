//! DICOM replay against files written by an independent writer (pydicom, installed into this
//! build's target folder as `.ci/run` does): a multi-frame XA run reads frame by frame with the
//! exact values written, and everything that is not a multi-frame X-ray run gets a clear error.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use gateway_site::imaging::dicom::{DicomReplay, XaRun};
use gateway_site::imaging::{FluoroSource, TwinInput};

/// `python3` with pydicom importable, installed once into the target folder if need be.
fn python_pydicom() -> Command {
    let deps = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pydeps");
    let probe = || {
        Command::new("python3")
            .env("PYTHONPATH", &deps)
            .args(["-c", "import pydicom"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !probe() {
        let status = Command::new("python3")
            .args(["-m", "pip", "install", "--quiet", "--target"])
            .arg(&deps)
            .arg("pydicom==3.0.1")
            .status()
            .expect("python3 is needed to write the DICOM fixtures with pydicom");
        assert!(status.success(), "pip install pydicom failed");
        assert!(probe(), "pydicom not importable after installing it");
    }
    let mut c = Command::new("python3");
    c.env("PYTHONPATH", &deps);
    c
}

/// The fixtures written into a folder of this test's own (tests run side by side).
fn fixtures(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tsg-dicom-{test}-{}", std::process::id()));
    let out = python_pydicom()
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/write_dicom.py"))
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "write_dicom.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

/// The patient's identifiers the fixtures carry (`write_dicom.py`, `PATIENT`).
const IDENTIFIERS: [&str; 9] = [
    "DOE^JANE",
    "MRN-0042-7731",
    "19610203",
    "NHS-943-476-5919",
    "Harbour Lane",
    "ACC-88-1207",
    "St Olav",
    "SMITH^ANNA",
    "JANE",
];

fn contains(hay: &[u8], needle: &str) -> bool {
    hay.windows(needle.len()).any(|w| w == needle.as_bytes())
}

/// Privacy (issue #15): a replayed DICOM run leaves the site as pixels and geometry only. The
/// reader keeps the pixel data, its size, bits and window, and nothing else (`SourceFrame` has
/// no other field); what the relay sends and records is made from that alone. Checked on the
/// bytes: the file holds the patient's name, IDs, birth date, address, accession number,
/// institution and referring physician, and no frame as the relay encodes it, in either codec,
/// holds any of them.
#[test]
fn patient_identifiers_in_a_replayed_run_never_leave_the_site() {
    use gateway_core::fluoro::{codec, Codec};
    let dir = fixtures("privacy");
    let file = std::fs::read(dir.join("xa16.dcm")).unwrap();
    for id in IDENTIFIERS {
        assert!(contains(&file, id), "the fixture lacks {id}");
    }
    let mut replay = DicomReplay::open(&[dir.join("xa16.dcm")], false).unwrap();
    let mut frames = 0;
    loop {
        let pulse = replay.pulse(&input());
        if pulse.is_empty() {
            break;
        }
        for f in pulse {
            frames += 1;
            let shown = format!("{f:?}");
            for codec_kind in [Codec::Png, Codec::Jpeg] {
                let bytes =
                    codec::encode(codec_kind, &f.pixels, f.width, f.height, f.window, 90).unwrap();
                for id in IDENTIFIERS {
                    assert!(!contains(&bytes, id), "{id} in a {codec_kind:?} frame");
                    assert!(!shown.contains(id), "{id} in the source frame");
                }
            }
        }
    }
    assert_eq!(frames, 3);
    let _ = std::fs::remove_dir_all(&dir);
}

fn input() -> TwinInput {
    TwinInput::default()
}

#[test]
fn a_multi_frame_xa_run_replays_exactly_and_anything_else_is_a_clear_error() {
    let dir = fixtures("replay");
    let (rows, cols) = (4usize, 8usize);

    // 16-bit, 12 stored, MONOCHROME2, explicit VR, window centre 2000 / width 3000.
    let run = XaRun::open(&dir.join("xa16.dcm")).unwrap();
    assert_eq!((run.frames, run.width, run.height, run.bits), (3, 8, 4, 12));
    assert_eq!(run.window, (500, 3500));
    for k in 0..3 {
        let expect: Vec<u16> = (0..rows * cols).map(|i| (100 * k + i) as u16).collect();
        assert_eq!(run.frame(k), expect, "frame {k}");
    }

    // 8-bit MONOCHROME1, implicit VR: inverted so that dense is dark; window from frame 0.
    let mono1 = XaRun::open(&dir.join("xa8_mono1.dcm")).unwrap();
    assert_eq!((mono1.frames, mono1.bits), (2, 8));
    let expect: Vec<u16> = (0..rows * cols)
        .map(|i| 255 - ((10 + i) % 256) as u16)
        .collect();
    assert_eq!(mono1.frame(1), expect);
    assert_eq!(mono1.window, (255 - 31, 255));

    // Biplane replay: both planes per pulse until the longer run ends, then nothing (the view
    // goes stale on the remote).
    let mut replay =
        DicomReplay::open(&[dir.join("xa16.dcm"), dir.join("xa8_mono1.dcm")], false).unwrap();
    assert_eq!(replay.planes(), 2);
    let counts: Vec<usize> = (0..4).map(|_| replay.pulse(&input()).len()).collect();
    assert_eq!(counts, [2, 2, 1, 0]);
    let mut looping = DicomReplay::open(&[dir.join("xa16.dcm")], true).unwrap();
    let ids: Vec<u16> = (0..5)
        .map(|_| looping.pulse(&input())[0].pixels[0])
        .collect();
    assert_eq!(ids, [0, 100, 200, 0, 100], "starts over with png_loop");

    // What is refused, and that the error says why.
    let why = |name: &str| XaRun::open(&dir.join(name)).unwrap_err();
    let ct = why("ct.dcm");
    assert!(
        ct.contains("CT Image Storage") && ct.contains("not an X-ray"),
        "{ct}"
    );
    let single = why("xa_single.dcm");
    assert!(single.contains("multi-frame"), "{single}");
    let jpeg = why("xa_jpeg.dcm");
    assert!(
        jpeg.contains("1.2.840.10008.1.2.4.70") && jpeg.contains("native"),
        "{jpeg}"
    );
    let junk = why("not-dicom.dcm");
    assert!(junk.contains("not a DICOM file"), "{junk}");
    let missing = why("no-such-file.dcm");
    assert!(missing.contains("not a DICOM file"), "{missing}");
    // Start-up names the configuration field and the file.
    let err = DicomReplay::open(&[dir.join("xa16.dcm"), dir.join("ct.dcm")], false)
        .err()
        .unwrap();
    assert!(err.what.contains("fluoro.dicom_files") && err.what.contains("ct.dcm"));
    let _ = std::fs::remove_dir_all(&dir);
}
