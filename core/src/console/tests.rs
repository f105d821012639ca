//! The console page's rules in simulated time.

use super::*;
use crate::fluoro::frame_id;

fn live(plane: u8, pulse: u64) -> FrameHeader {
    crate::fluoro::test_live_header(7, 2, plane, pulse)
}

fn beat(visible: bool, painted: [Option<u64>; 2], deadman: bool) -> Vec<u8> {
    serde_json::to_vec(&PageMessage {
        visible,
        painted,
        deadman,
        twist: [0.5, 0.0, 0.0, 0.0, 0.0, 0.0],
        guidewire: 0.0,
        catheter: 0.0,
        null_space: false,
        goto: None,
    })
    .unwrap()
}

fn ms(v: u64) -> Time {
    Time::from_millis(v)
}

/// A page attached, both planes' pulse-1 frames served and painted, the deadman released once
/// and then held: able to move at 16 ms.
fn moving_page() -> PageView {
    let mut p = PageView::new();
    p.attach().unwrap();
    for plane in 0..2 {
        p.on_served(&live(plane, 1));
    }
    let ids = [Some(frame_id(1, 0)), Some(frame_id(1, 1))];
    p.on_message(ms(0), &beat(true, ids, false)).unwrap();
    p.on_message(ms(16), &beat(true, ids, true)).unwrap();
    assert!(p.intent(ms(16)).deadman);
    p
}

#[test]
fn without_a_page_nothing_moves_and_nothing_is_shown() {
    let mut p = PageView::new();
    assert_eq!(p.fault(ms(0)), Some(PageFault::NoPage));
    assert_eq!(p.intent(ms(0)), PageIntent::default());
    assert_eq!(p.shown(ms(0)), None);
}

#[test]
fn a_served_frame_counts_as_shown_only_once_the_page_says_it_painted_it() {
    let mut p = PageView::new();
    p.attach().unwrap();
    p.on_served(&live(0, 1));
    p.on_served(&live(1, 1));
    // Served (decoded, on its way to the canvas) but not painted: nothing shown.
    p.on_message(ms(0), &beat(true, [None, None], false))
        .unwrap();
    assert_eq!(p.shown(ms(0)), None);
    // Plane A painted, B not yet: the stalest-plane rule reports nothing until both are.
    p.on_message(ms(16), &beat(true, [Some(frame_id(1, 0)), None], false))
        .unwrap();
    assert_eq!(p.shown(ms(16)), None);
    let newly = p
        .on_message(
            ms(33),
            &beat(true, [Some(frame_id(1, 0)), Some(frame_id(1, 1))], false),
        )
        .unwrap();
    assert_eq!(newly.len(), 1, "only plane B is new");
    assert_eq!(
        p.shown(ms(33)),
        Some(ShownFrame {
            plane: 0,
            id: frame_id(1, 0)
        })
    );
}

#[test]
fn an_id_never_served_to_the_page_is_not_a_view() {
    let mut p = PageView::new();
    p.attach().unwrap();
    p.on_served(&live(0, 1));
    p.on_served(&live(1, 1));
    // A page (or anything speaking for it) claiming a newer frame than it was given.
    p.on_message(
        ms(0),
        &beat(true, [Some(frame_id(9, 0)), Some(frame_id(9, 1))], false),
    )
    .unwrap();
    assert_eq!(p.shown(ms(0)), None);
    assert_eq!(p.counts().unserved, 2);
}

#[test]
fn a_frozen_review_frame_stays_the_stalest_and_is_never_fresh() {
    let mut p = moving_page();
    // New frames are served, but the page keeps the frozen pulse-1 frame on plane A.
    for pulse in 2..6 {
        p.on_served(&live(0, pulse));
        p.on_served(&live(1, pulse));
    }
    p.on_message(
        ms(300),
        &beat(true, [Some(frame_id(1, 0)), Some(frame_id(5, 1))], true),
    )
    .unwrap();
    assert_eq!(
        p.shown(ms(300)),
        Some(ShownFrame {
            plane: 0,
            id: frame_id(1, 0)
        }),
        "the command reports the frozen frame, whose age the site sees grow"
    );
}

#[test]
fn a_page_silent_for_more_than_50_ms_releases_the_deadman() {
    let mut p = moving_page();
    assert!(p.intent(ms(16 + 50)).deadman, "at the limit still alive");
    let at = ms(16 + 51);
    assert_eq!(p.fault(at), Some(PageFault::Silent));
    assert!(!p.intent(at).deadman);
    assert_eq!(p.shown(at), None);
    assert_eq!(p.counts().faults, 1);
}

#[test]
fn a_page_that_says_it_is_hidden_releases_at_once() {
    let mut p = moving_page();
    let ids = [Some(frame_id(1, 0)), Some(frame_id(1, 1))];
    p.on_message(ms(20), &beat(false, ids, true)).unwrap();
    assert_eq!(p.fault(ms(20)), Some(PageFault::Hidden));
    assert!(!p.intent(ms(20)).deadman);
}

#[test]
fn motion_does_not_resume_by_itself_when_the_page_comes_back_with_the_key_held() {
    let mut p = moving_page();
    let ids = [Some(frame_id(1, 0)), Some(frame_id(1, 1))];
    // Frozen for 200 ms: the remote releases.
    assert!(!p.intent(ms(216)).deadman);
    // The page thaws with the deadman still down: still released.
    p.on_message(ms(220), &beat(true, ids, true)).unwrap();
    assert_eq!(p.fault(ms(220)), None);
    assert!(!p.intent(ms(220)).deadman);
    assert!(p.awaiting_release());
    // The operator lets go and presses again.
    p.on_message(ms(236), &beat(true, ids, false)).unwrap();
    assert!(!p.intent(ms(236)).deadman);
    p.on_message(ms(252), &beat(true, ids, true)).unwrap();
    assert!(p.intent(ms(252)).deadman);
}

#[test]
fn a_freshly_attached_page_with_the_key_already_down_does_not_move() {
    let mut p = PageView::new();
    p.attach().unwrap();
    p.on_message(ms(0), &beat(true, [None, None], true))
        .unwrap();
    assert!(!p.intent(ms(0)).deadman);
}

#[test]
fn a_second_page_is_refused_while_one_is_attached() {
    let mut p = moving_page();
    assert_eq!(p.attach(), Err(PageBusy));
    assert!(
        p.intent(ms(20)).deadman,
        "the first page keeps the controls"
    );
    assert_eq!(p.counts().busy, 1);
    p.detach();
    assert_eq!(p.fault(ms(21)), Some(PageFault::Closed));
    assert!(!p.intent(ms(21)).deadman);
    p.attach().unwrap();
}

#[test]
fn bad_messages_are_refused_and_release_the_deadman() {
    let ids = [Some(frame_id(1, 0)), Some(frame_id(1, 1))];
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (b"not json".to_vec(), "Malformed"),
        (
            br#"{"visible":true,"painted":[null,null],"deadman":true,"speed":9}"#.to_vec(),
            "Malformed",
        ),
        (
            br#"{"visible":true,"painted":[null,null],"deadman":true,"twist":[2,0,0,0,0,0]}"#
                .to_vec(),
            "OutOfRange",
        ),
        (
            br#"{"visible":true,"painted":[null,null],"deadman":true,"guidewire":-1.5}"#.to_vec(),
            "OutOfRange",
        ),
        (vec![b' '; MAX_PAGE_MESSAGE + 1], "TooLong"),
        (
            br#"{"visible":true,"painted":[null,null],"deadman":true,"goto":256}"#.to_vec(),
            "Malformed",
        ),
        (
            br#"{"visible":true,"painted":[null,null],"deadman":true,"goto":-1}"#.to_vec(),
            "Malformed",
        ),
        (
            br#"{"visible":true,"painted":[null,null],"deadman":true,"goto":0,"null_space":true}"#
                .to_vec(),
            "OutOfRange",
        ),
    ];
    for (bytes, kind) in cases {
        let mut p = moving_page();
        let e = p.on_message(ms(20), &bytes).unwrap_err();
        assert!(format!("{e:?}").starts_with(kind), "{e:?}");
        assert_eq!(p.fault(ms(20)), Some(PageFault::Refused));
        assert!(!p.intent(ms(20)).deadman);
        // A good message afterwards clears the refusal, but the deadman must be released once.
        p.on_message(ms(30), &beat(true, ids, true)).unwrap();
        assert!(!p.intent(ms(30)).deadman);
    }
}

#[test]
fn a_held_go_to_pose_is_the_commands_mode_and_letting_it_go_is_position_control() {
    let ids = [Some(frame_id(1, 0)), Some(frame_id(1, 1))];
    let mut p = moving_page();
    let go = |i: Option<u8>| {
        format!(
            r#"{{"visible":true,"painted":[{},{}],"deadman":true,"goto":{}}}"#,
            ids[0].unwrap(),
            ids[1].unwrap(),
            i.map_or("null".into(), |i| i.to_string())
        )
    };
    p.on_message(ms(20), go(Some(3)).as_bytes()).unwrap();
    let i = p.intent(ms(20));
    assert!(i.deadman);
    assert_eq!(i.mode, ModeRequest::GoToPose(3));
    p.on_message(ms(36), go(None).as_bytes()).unwrap();
    assert_eq!(p.intent(ms(36)).mode, ModeRequest::Position);
    // A page that stops while going to a pose releases the deadman like any other.
    p.on_message(ms(40), go(Some(3)).as_bytes()).unwrap();
    assert_eq!(p.intent(ms(91)), PageIntent::default());
}

#[test]
fn the_served_memory_is_bounded() {
    let mut p = PageView::new();
    p.attach().unwrap();
    for pulse in 0..10_000 {
        p.on_served(&live(0, pulse));
    }
    assert_eq!(p.served[0].len(), SERVED_REMEMBERED);
}

#[test]
fn proctor_messages_are_told_apart_from_heartbeats_and_checked() {
    use super::page_proctor;
    use crate::proctor::ProctorMsg;
    assert_eq!(
        page_proctor(br#"{"visible":true,"painted":[null,null],"deadman":false}"#),
        None
    );
    assert_eq!(
        page_proctor(br#" { "proctor": {"kind":"chat","text":"hello"}}"#),
        Some(Ok(ProctorMsg::Chat {
            text: "hello".into()
        }))
    );
    for bad in [
        &br#"{"proctor":{"kind":"chat","text":""}}"#[..],
        br#"{"proctor":{"kind":"chat","text":"x"},"deadman":true}"#,
        br#"{"proctor":{"kind":"pointer","plane":3,"frame":1,"at":[0.5,0.5]}}"#,
    ] {
        assert!(
            matches!(page_proctor(bad), Some(Err(_))),
            "{}",
            String::from_utf8_lossy(bad)
        );
    }
}

#[test]
fn authority_messages_are_told_apart_from_heartbeats_and_checked() {
    assert_eq!(
        page_authority(br#"{"authority":"request"}"#),
        Some(Ok(AuthorityIntent::Request))
    );
    assert_eq!(
        page_authority(br#" { "authority" : "release" }"#),
        Some(Ok(AuthorityIntent::Release))
    );
    assert!(matches!(
        page_authority(br#"{"authority":"take"}"#),
        Some(Err(_))
    ));
    assert!(matches!(
        page_authority(br#"{"authority":"request","deadman":true}"#),
        Some(Err(_))
    ));
    // A heartbeat, a proctor message, a key that only begins the same: not authority.
    assert_eq!(
        page_authority(br#"{"visible":true,"painted":[null,null],"deadman":false}"#),
        None
    );
    assert_eq!(
        page_authority(br#"{"proctor":{"chat":{"text":"x"}}}"#),
        None
    );
    assert_eq!(page_authority(br#"{"authorityx":"request"}"#), None);
    assert_eq!(page_proctor(br#"{"authority":"request"}"#), None);
    assert_eq!(page_proctor(br#"{"proctorx":1}"#), None);
    let long = format!(r#"{{"authority":"request"{}}}"#, " ".repeat(100));
    assert!(matches!(page_authority(long.as_bytes()), Some(Err(_))));
}
