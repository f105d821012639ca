//! The site's OpenIGTLink server (issue #16) against an independent peer: PyPI's pyigtl, and the
//! protocol read by hand in Python (struct, crcmod), over a real socket from a real site.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;

use crate::common::*;

/// Frames of `w` × `h` 16-bit values, a pattern per plane and frame (so a swapped plane, a
/// transposed image or a wrong byte order cannot match): written as PNGs under `dir/A`,
/// `dir/B`; each frame's values as big-endian bytes, row by row, in hex, per plane.
fn write_frames(dir: &Path, w: u32, h: u32, n: u32) -> [Vec<String>; 2] {
    let mut sums: [Vec<String>; 2] = Default::default();
    for (plane, name) in ["A", "B"].iter().enumerate() {
        let folder = dir.join(name);
        std::fs::create_dir_all(&folder).unwrap();
        for k in 0..n {
            let values: Vec<u16> = (0..h)
                .flat_map(|y| {
                    (0..w).map(move |x| {
                        ((x * 37 + y * 101 + plane as u32 * 1000 + k * 7) % 4096) as u16
                    })
                })
                .collect();
            let be: Vec<u8> = values.iter().flat_map(|v| v.to_be_bytes()).collect();
            let file = std::fs::File::create(folder.join(format!("{k:03}.png"))).unwrap();
            let mut e = png::Encoder::new(std::io::BufWriter::new(file), w, h);
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::Sixteen);
            e.write_header().unwrap().write_image_data(&be).unwrap();
            sums[plane].push(be.iter().map(|x| format!("{x:02x}")).collect());
        }
    }
    sums
}

/// What the Python peer (`igtl_client.py`) received from the server on `port`, waiting also for
/// the devices in `more`.
fn pyigtl_client(port: u16, more: &[&str]) -> Value {
    let out = python_igtl()
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/e2e/igtl_client.py"
        ))
        .arg(port.to_string())
        .args(more)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "the Python client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn column(m: &Value, c: usize) -> [f64; 3] {
    std::array::from_fn(|r| m[r][c].as_f64().unwrap())
}

fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn slicers_client_receives_both_planes_pixel_exact_the_magnet_as_fk_and_the_state() {
    let (_serial, dir, _pki, port) = setup("igtl");
    let igtl_port = free_tcp_port();
    let (w, h) = (64u32, 48u32);
    let sums = write_frames(&dir.0.join("frames"), w, h, 4);
    let extra = format!(
        "[fluoro]\nsource = \"png\"\npng_dir = \"frames\"\npng_loop = true\ncodec = \"png\"\n\
         [[fluoro.planes]]\nlao_deg = 0.0\ncranial_deg = 0.0\n\
         [[fluoro.planes]]\nlao_deg = 90.0\ncranial_deg = 0.0\n\
         [igtl]\nenabled = true\nlisten = \"127.0.0.1:{igtl_port}\"\n"
    );
    let site = Site::in_dir(&dir, port, &extra, 60.0);
    let said = |site: &Site| {
        site.lines
            .lock()
            .unwrap()
            .iter()
            .any(|(_, l)| l.starts_with("site: OpenIGTLink (3D Slicer, PLUS) at 127.0.0.1:"))
    };
    let waited = std::time::Instant::now();
    while !said(&site) && waited.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        said(&site),
        "the site did not say where OpenIGTLink is: {:?}",
        site.lines.lock().unwrap()
    );
    let v = pyigtl_client(igtl_port, &[]);
    eprintln!("igtl: {v}");

    // Both planes: the source's frames to the bit, 16-bit, one slice of h rows of w columns.
    let config = gateway_site::config::SiteConfig::load(&dir.0.join("site.toml")).unwrap();
    // In the robot base frame: the patient frame's origin is the field target (the twin's).
    let origin_mm = config.settings.field_target.coords * 1e3;
    let iso: [f64; 3] = std::array::from_fn(|k| origin_mm[k] + config.file.fluoro.isocentre_mm[k]);
    // The detector's 300 mm seen at the isocentre (magnification 1.2 m / 0.75 m), over the image.
    let field_mm = 300.0 / (1.2 / 0.75);
    for (plane, (device, columns_axis)) in
        [("FluoroA", [1.0, 0.0, 0.0]), ("FluoroB", [0.0, 1.0, 0.0])]
            .iter()
            .enumerate()
    {
        let img = &v[device];
        assert_eq!(
            img["shape"],
            serde_json::json!([1, h, w]),
            "{device}: {img}"
        );
        // 16-bit unsigned, as sent (numpy names the big-endian kind `>u2`).
        assert!(
            matches!(img["dtype"].as_str(), Some(">u2" | "uint16")),
            "{device}: {}",
            img["dtype"]
        );
        assert!(
            sums[plane].contains(&img["pixels_hex"].as_str().unwrap().to_string()),
            "{device}: the pixels are none of the plane's frames"
        );
        let m = &img["ijk_to_world"];
        let (si, sj) = (field_mm / f64::from(w), field_mm / f64::from(h));
        let i = column(m, 0);
        let j = column(m, 1);
        assert!(
            close(i, columns_axis.map(|a| a * si), 1e-3),
            "{device} i: {i:?}"
        );
        assert!(close(j, [0.0, 0.0, -sj], 1e-3), "{device} j: {j:?}");
        // pyigtl turns the specification's centre into the first pixel's corner: back to the
        // centre, it is the isocentre.
        let origin = column(m, 3);
        let centre: [f64; 3] = std::array::from_fn(|r| {
            origin[r] + i[r] * f64::from(w - 1) / 2.0 + j[r] * f64::from(h - 1) / 2.0
        });
        assert!(
            close(centre, iso, 1e-2),
            "{device} centre {centre:?} vs {iso:?}"
        );
    }

    // The magnet: the forward kinematics of the joints the site holds (no operator: its start),
    // as `gateway-site plan fk` computes them, in mm.
    let fk = config.arm.forward(&config.start);
    let t = &v["MagnetToRobotBase"]["matrix"];
    let r = fk.magnet.rotation.to_rotation_matrix();
    for row in 0..3 {
        for col in 0..3 {
            let got = t[row][col].as_f64().unwrap();
            assert!((got - r[(row, col)]).abs() < 1e-5, "R[{row}][{col}] {got}");
        }
        let got = t[row][3].as_f64().unwrap();
        let want = fk.magnet.translation.vector[row] * 1e3;
        assert!((got - want).abs() < 1e-2, "t[{row}] {got} vs {want} mm");
    }
    let raw = &v["raw"];
    assert_eq!(raw["bad_crc"], 0, "{raw}");
    let p = raw["position"].as_array().unwrap();
    let q = fk.magnet.rotation.coords;
    for (k, want) in [
        fk.magnet.translation.vector.x * 1e3,
        fk.magnet.translation.vector.y * 1e3,
        fk.magnet.translation.vector.z * 1e3,
    ]
    .iter()
    .enumerate()
    {
        assert!((p[k].as_f64().unwrap() - want).abs() < 1e-2, "{p:?}");
    }
    let dot: f64 = (0..4)
        .map(|k| p[3 + k].as_f64().unwrap() * [q.x, q.y, q.z, q.w][k])
        .sum();
    assert!(dot.abs() > 1.0 - 1e-5, "quaternion {p:?} vs {q:?}");
    // The state: armed, nobody driving: ready, OK (1), named.
    let status = &raw["status"];
    assert_eq!(status["code"], 1, "{status}");
    assert_eq!(status["name"], "Ready", "{status}");
    for kind in [
        "IMAGE:FluoroA",
        "TRANSFORM:MagnetToRobotBase",
        "POSITION:MagnetToRobotBase",
        "STATUS:Supervisor",
    ] {
        assert!(
            raw["seen"][kind].as_u64().unwrap_or(0) >= 1,
            "{kind}: {raw}"
        );
    }
    // A client sending garbage is closed; a well-formed one is served on.
    assert_eq!(v["garbage_closed"], true);
    assert_eq!(v["well_formed_served"], true);

    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    let igtl = &s["igtl"];
    eprintln!("igtl: site {igtl}");
    assert!(num(&s, &["igtl", "clients"]) >= 4.0, "{igtl}");
    assert_eq!(num(&s, &["igtl", "closed_bad"]), 1.0, "{igtl}");
    assert!(num(&s, &["igtl", "images_sent"]) >= 2.0, "{igtl}");
    // Nothing a client sent moved anything, or reached the supervisor.
    assert_eq!(num(&s, &["accepted"]), 0.0, "{s}");
    assert!(s["max_magnet_travel_m"].as_f64().unwrap() < 1e-9, "{s}");
}

#[test]
fn with_the_twin_the_predicted_tip_arrives_as_a_transform() {
    let (_serial, dir, _pki, port) = setup("igtl-twin");
    let igtl_port = free_tcp_port();
    let extra = format!(
        "[fluoro]\npixels = 256\n[igtl]\nenabled = true\nlisten = \"127.0.0.1:{igtl_port}\"\n"
    );
    let site = Site::in_dir(&dir, port, &extra, 60.0);
    std::thread::sleep(Duration::from_secs(2));
    let v = pyigtl_client(igtl_port, &["TipToRobotBase"]);
    let tip = &v["TipToRobotBase"]["matrix"];
    assert!(tip.is_array(), "no tip: {v}");
    // A rotation (orthonormal columns) and a position near the isocentre (the wire is in the
    // head the C-arms look at).
    for c in 0..3 {
        let col = column(tip, c);
        let n: f64 = col.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 1e-4, "column {c}: {col:?}");
    }
    let z = column(tip, 2);
    let x = column(tip, 0);
    assert!((0..3).map(|k| z[k] * x[k]).sum::<f64>().abs() < 1e-4);
    let config = gateway_site::config::SiteConfig::load(&dir.0.join("site.toml")).unwrap();
    let origin_mm = config.settings.field_target.coords * 1e3;
    let iso: [f64; 3] = std::array::from_fn(|k| origin_mm[k] + config.file.fluoro.isocentre_mm[k]);
    let at = column(tip, 3);
    let d = (0..3).map(|k| (at[k] - iso[k]).powi(2)).sum::<f64>().sqrt();
    assert!(
        d < 200.0,
        "the tip {at:?} is {d:.0} mm from the isocentre {iso:?}"
    );
    assert_eq!(v["raw"]["bad_crc"], 0);
    interrupt(&site.child);
    let _ = site.finish(&dir.0.join("site.json"));
}

/// The console's own OpenIGTLink server (`gateway-remote --igtl`, issue #16: "a server at both
/// gateways"), for a Slicer on the operator's machine, against the site's in the same run, both
/// read by the independent peer: the frames the console shows (8-bit, placed by the C-arm
/// geometry the site's scene publishes, the same placement as the site's), the magnet where the
/// site's forward kinematics put it, the tip, the state; garbage closes only its client.
#[test]
fn the_consoles_server_gives_slicer_the_frames_it_shows_placed_and_posed_as_the_sites() {
    let (_serial, dir, pki, port) = setup("igtl-remote");
    let (site_igtl, remote_igtl) = (free_tcp_port(), free_tcp_port());
    let extra = format!(
        "[fluoro]\npixels = 256\n[igtl]\nenabled = true\nlisten = \"127.0.0.1:{site_igtl}\"\n"
    );
    let site = Site::in_dir(&dir, port, &extra, 60.0);
    // An operator that never holds the deadman: the arm stays where it started.
    let script = script(&dir.0, 1000.0);
    let listen = format!("127.0.0.1:{remote_igtl}");
    let console = remote(
        port,
        &pki,
        "operator",
        &script,
        40.0,
        &dir.0.join("remote.json"),
        &["--igtl", &listen],
    );
    let reap = Reap(console.id());
    std::thread::sleep(Duration::from_secs(3));
    let at_console = pyigtl_client(remote_igtl, &["TipToRobotBase"]);
    let at_site = pyigtl_client(site_igtl, &["TipToRobotBase"]);
    eprintln!("igtl: console {at_console}");

    for device in ["FluoroA", "FluoroB"] {
        let (c, s) = (&at_console[device], &at_site[device]);
        assert_eq!(c["type"], "IMAGE", "{device}: {c}");
        // The frame as the console shows it: 8-bit display levels, as big as it arrived.
        assert_eq!(c["dtype"], "uint8", "{device}: {}", c["dtype"]);
        let shape = c["shape"].as_array().unwrap();
        let (h, w) = (shape[1].as_f64().unwrap(), shape[2].as_f64().unwrap());
        assert!(w >= 64.0 && h >= 64.0, "{device}: {shape:?}");
        let hex = c["pixels_hex"].as_str().unwrap();
        assert!(
            hex.len() > 1000 && hex.chars().any(|ch| ch != '0'),
            "{device}: an empty picture"
        );
        // Placed as the site places its own (which the test above checks against the C-arm):
        // the same axes and centre, the spacing scaled by the size it arrived at.
        let sw = s["shape"][2].as_f64().unwrap();
        let sh = s["shape"][1].as_f64().unwrap();
        let (cm, sm) = (&c["ijk_to_world"], &s["ijk_to_world"]);
        for (col, ratio) in [(0, sw / w), (1, sh / h)] {
            let want = column(sm, col).map(|x| x * ratio);
            let got = column(cm, col);
            assert!(
                close(got, want, 1e-3),
                "{device} axis {col}: {got:?} vs {want:?}"
            );
        }
        let centre = |m: &Value, w: f64, h: f64| -> [f64; 3] {
            let (o, i, j) = (column(m, 3), column(m, 0), column(m, 1));
            std::array::from_fn(|r| o[r] + i[r] * (w - 1.0) / 2.0 + j[r] * (h - 1.0) / 2.0)
        };
        let (cc, sc) = (centre(cm, w, h), centre(sm, sw, sh));
        assert!(close(cc, sc, 1e-2), "{device} centre {cc:?} vs {sc:?}");
    }
    // The magnet and the tip where the site's own server puts them (through the scene's
    // f32s: within a micrometre and 1e-5 of a rotation).
    for (device, tol_mm) in [("MagnetToRobotBase", 1e-3), ("TipToRobotBase", 0.5)] {
        let (c, s) = (&at_console[device]["matrix"], &at_site[device]["matrix"]);
        assert!(c.is_array(), "{device} at the console: {at_console}");
        for col in 0..3 {
            let (a, b) = (column(c, col), column(s, col));
            assert!(close(a, b, 1e-4), "{device} column {col}: {a:?} vs {b:?}");
        }
        let (a, b) = (column(c, 3), column(s, 3));
        assert!(close(a, b, tol_mm), "{device} position: {a:?} vs {b:?}");
    }
    let (cs, ss) = (&at_console["raw"]["status"], &at_site["raw"]["status"]);
    assert_eq!(cs["name"], ss["name"], "{cs} vs {ss}");
    assert_eq!(cs["code"], ss["code"], "{cs} vs {ss}");
    assert_eq!(at_console["raw"]["bad_crc"], 0);
    assert_eq!(at_console["garbage_closed"], true);
    assert_eq!(at_console["well_formed_served"], true);

    // The site goes away: the console's server must not keep reporting its last state as
    // current. Past the console's stale limit, STATUS is a time-out named NoSiteState.
    interrupt(&site.child);
    let s = site.finish(&dir.0.join("site.json"));
    // The console drove nothing (its deadman never held), and nothing its clients sent did.
    assert!(s["max_magnet_travel_m"].as_f64().unwrap() < 1e-9, "{s}");
    std::thread::sleep(Duration::from_secs(1));
    let after = pyigtl_client(remote_igtl, &[]);
    let status = &after["raw"]["status"];
    assert_eq!(status["code"], 7, "{status}");
    assert_eq!(status["name"], "NoSiteState", "{status}");
    assert!(
        status["text"]
            .as_str()
            .is_some_and(|t| t.starts_with("no state from the site for")),
        "{status}"
    );

    interrupt(&console);
    wait_ok(console);
    reap.done();
    let r = read(&dir.0.join("remote.json"));
    let igtl = &r["igtl"];
    eprintln!("igtl: console {igtl}, at {}", r["igtl_url"]);
    assert_eq!(r["igtl_url"], format!("igtl://{listen}"));
    // One garbage client per reading: each closed, only it.
    assert_eq!(num(&r, &["igtl", "closed_bad"]), 2.0, "{igtl}");
    assert!(num(&r, &["igtl", "images_sent"]) >= 2.0, "{igtl}");
}
