//! The codec against the protocol's own published messages (the OpenIGTLink library's
//! serialized test data, `Testing/igtlutil/igtl_test_data_{transform,status,position}.h`: the
//! gold standard its C tests compare byte for byte) and the CRC's catalogued check value.

use super::*;

/// The gold messages, as hex (header then body).
const TRANSFORM_GOLD: &str = "0001 5452414e53464f524d000000 4465766963654e616d6500000000000000000000 00000000499602d2 0000000000000030 f6dd2b8eb4df6dd2 \
    bf7473cd3e4959e6 be63dd98be4959e6 3e12491b3f7852d6 3e63dd983f7852d6 bdc830ae42383660 419bc46742383660";
const STATUS_GOLD: &str = "0001 535441545553000000000000 4465766963654e616d6500000000000000000000 00000000499602d4 0000000000000036 98ee43eed8e431cf \
    000f 000000000000000a 414354554154 4f525f44495341424c4544000000 4163747561746f72204120697320646973 61626c65642e00";
const POSITION_GOLD: &str = "0001 504f534954494f4e00000000 4465766963654e616d6500000000000000000000 00000000499602d2 000000000000001c 6bc8d6282b79a3a1 \
    423836604 19bc467 4238366000000000 3f13cd3a3f13cd3a 3eaaaaab";

fn hex(s: &str) -> Vec<u8> {
    let digits: Vec<u8> = s.bytes().filter(u8::is_ascii_hexdigit).collect();
    digits
        .chunks(2)
        .map(|p| u8::from_str_radix(std::str::from_utf8(p).unwrap(), 16).unwrap())
        .collect()
}

#[test]
fn the_crc_is_crc64_ecma_182() {
    assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
    assert_eq!(crc64(b""), 0);
}

#[test]
fn a_transform_is_byte_for_byte_the_published_one() {
    // The library's test fills the 12 floats in wire order: column by column.
    let t = [
        -0.954892f32,
        0.196632,
        -0.222525,
        -0.196632,
        0.142857,
        0.970014,
        0.222525,
        0.970014,
        -0.0977491,
        46.0531,
        19.4709,
        46.0531,
    ];
    let m: [[f32; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| t[c * 3 + r]));
    let gold = hex(TRANSFORM_GOLD);
    assert_eq!(gold.len(), HEADER_LEN + 48);
    assert_eq!(transform("DeviceName", 1_234_567_890, &m), gold);
}

#[test]
fn a_status_is_byte_for_byte_the_published_one() {
    let gold = hex(STATUS_GOLD);
    assert_eq!(gold.len(), HEADER_LEN + 54);
    let msg = status(
        "DeviceName",
        1_234_567_892,
        15, // DISABLED
        0x0A,
        "ACTUATOR_DISABLED",
        "Actuator A is disabled.",
    );
    assert_eq!(msg, gold);
}

#[test]
fn a_position_is_byte_for_byte_the_published_one() {
    let gold = hex(POSITION_GOLD);
    assert_eq!(gold.len(), HEADER_LEN + 28);
    let msg = position(
        "DeviceName",
        1_234_567_890,
        [46.0531, 19.4709, 46.0531],
        [0.0, 0.577_350_27, 0.577_350_27, 0.333_333_34],
    );
    assert_eq!(msg, gold);
}

#[test]
fn headers_read_back_and_the_timestamp_is_seconds_and_a_binary_fraction() {
    let gold = hex(STATUS_GOLD);
    let h = Header::parse(gold[..HEADER_LEN].try_into().unwrap()).unwrap();
    assert_eq!(
        h,
        Header {
            version: 1,
            kind: "STATUS".into(),
            device: "DeviceName".into(),
            timestamp: 1_234_567_892,
            body_size: 54,
            crc: 0x98ee_43ee_d8e4_31cf,
        }
    );
    assert_eq!(h.to_bytes().as_slice(), &gold[..HEADER_LEN]);
    assert_eq!(timestamp(1_500_000_000), (1 << 32) | (1 << 31));
    assert_eq!(timestamp(7_000_000_000), 7 << 32);
}

#[test]
fn an_image_header_is_the_72_bytes_the_specification_lays_out() {
    let g = ImageGeometry {
        size: [4, 2],
        spacing: [0.5, 0.25, 1.0],
        directions: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]],
        centre: [10.0, 20.0, 30.0],
    };
    let pixels: Vec<u8> = (0..8).collect();
    let msg = image("FluoroA", timestamp(0), &g, Pixels::U8(&pixels)).unwrap();
    let body = &msg[HEADER_LEN..];
    assert_eq!(body.len(), 72 + 8);
    assert_eq!(&body[..6], &[0, 1, 1, 3, 1, 1]);
    assert_eq!(&body[6..12], &[0, 4, 0, 2, 0, 1]);
    let f = |i: usize| f32::from_be_bytes(body[12 + 4 * i..16 + 4 * i].try_into().unwrap());
    let matrix: Vec<f32> = (0..12).map(f).collect();
    assert_eq!(
        matrix,
        [0.5, 0.0, 0.0, 0.0, -0.25, 0.0, 0.0, 0.0, 1.0, 10.0, 20.0, 30.0]
    );
    assert_eq!(&body[60..72], &[0, 0, 0, 0, 0, 0, 0, 4, 0, 2, 0, 1]);
    assert_eq!(&body[72..], pixels.as_slice());
    let h = Header::parse(msg[..HEADER_LEN].try_into().unwrap()).unwrap();
    assert_eq!((h.kind.as_str(), h.device.as_str()), ("IMAGE", "FluoroA"));
    assert_eq!(h.crc, crc64(body));
    assert!(image("FluoroA", 0, &g, Pixels::U8(&pixels[1..])).is_none());
    // 16-bit: scalar type 5, big-endian values.
    let wide: Vec<u16> = (0..8).map(|v| 0x0100 * v + 1).collect();
    let msg = image("FluoroB", 0, &g, Pixels::U16(&wide)).unwrap();
    let body = &msg[HEADER_LEN..];
    assert_eq!(body[3], 5);
    assert_eq!(&body[72..76], &[0x00, 0x01, 0x01, 0x01]);
    assert_eq!(body.len(), 72 + 16);
}

#[test]
fn a_clients_stream_is_framed_in_any_pieces_and_bad_messages_are_refused() {
    let mut stream = hex(STATUS_GOLD);
    stream.extend(hex(TRANSFORM_GOLD));
    stream.extend(message("GET_CAPABIL", "", 0, b""));
    // Byte by byte, in pieces of 7, all at once: three messages each time.
    for piece in [1, 7, stream.len()] {
        let mut rx = Incoming::default();
        for chunk in stream.chunks(piece) {
            rx.push(chunk).unwrap();
        }
        assert_eq!(rx.messages, 3, "pieces of {piece}");
    }
    // A flipped body bit, an oversized body, an unknown header version, a name with a byte
    // after its NUL.
    let mut altered = hex(TRANSFORM_GOLD);
    altered[HEADER_LEN + 3] ^= 1;
    assert_eq!(Incoming::default().push(&altered), Err(IgtlError::BadCrc));
    let mut huge = Header::parse(altered[..HEADER_LEN].try_into().unwrap()).unwrap();
    huge.body_size = MAX_INCOMING_BODY + 1;
    assert_eq!(
        Incoming::default().push(&huge.to_bytes()),
        Err(IgtlError::TooLarge(MAX_INCOMING_BODY + 1))
    );
    let mut v9 = hex(TRANSFORM_GOLD);
    v9[1] = 9;
    assert_eq!(Incoming::default().push(&v9), Err(IgtlError::Version(9)));
    let mut junk = hex(TRANSFORM_GOLD);
    junk[13] = b'x';
    assert_eq!(
        Incoming::default().push(&junk),
        Err(IgtlError::NotAscii("type"))
    );
}

#[test]
fn the_supervisors_state_is_shown_with_the_specifications_status_codes() {
    use crate::supervisor::{Reason, State};
    let code = |s, r| status_of(s, r).0 as u16;
    assert_eq!(code(State::Teleop, Reason::empty()), 1);
    assert_eq!(code(State::LocalControl, Reason::LOCAL_CONTROL), 14);
    assert_eq!(code(State::EStop, Reason::ESTOP), 3);
    assert_eq!(code(State::Hold, Reason::COMMAND_EXPIRED), 7);
    assert_eq!(code(State::Hold, Reason::DEADMAN_RELEASED), 13);
    assert_eq!(code(State::Fault, Reason::FAULT), 18);
    assert!(State::ALL
        .iter()
        .all(|s| status_of(*s, Reason::empty()).1.len() <= 20));
}

#[test]
fn a_console_whose_site_state_is_stale_reports_a_time_out_not_the_last_state() {
    use crate::supervisor::{Reason, State};
    use std::time::Duration;
    let limit = crate::console::SITE_STATE_STALE_AFTER;
    assert_eq!(
        console_status_of(State::Teleop, Reason::empty(), limit),
        (StatusCode::Ok, "Teleop")
    );
    assert_eq!(
        console_status_of(
            State::Teleop,
            Reason::empty(),
            limit + Duration::from_millis(1)
        ),
        (StatusCode::TimeOut, "NoSiteState")
    );
    assert_eq!(
        console_status_of(State::EStop, Reason::ESTOP, Duration::from_secs(60)).0,
        StatusCode::TimeOut
    );
}
