//! The recording format: round trip, crash truncation, recovery, tamper evidence, and replay.

mod replay_common;
use replay_common::{command, replay, reply_times, supervisor};

use std::io::Cursor;

use gateway_core::latency::ProbeReply;
use gateway_core::protocol::SessionId;
use gateway_core::record::journal::{apply, Entry, Input, Output};
use gateway_core::record::{self, schema, topics, Header, Integrity, RecordWriter};
use gateway_core::supervisor::{Measured, Role, StaffAction, Supervisor};
use gateway_core::time::Time;
use ring::rand::SystemRandom;
use ring::signature::{EcdsaKeyPair, KeyPair, ECDSA_P256_SHA256_ASN1_SIGNING};

struct Key {
    pair: EcdsaKeyPair,
    rng: SystemRandom,
}

impl Key {
    fn new() -> Self {
        let rng = SystemRandom::new();
        let pkcs8 = EcdsaKeyPair::generate_pkcs8(&ECDSA_P256_SHA256_ASN1_SIGNING, &rng).unwrap();
        let pair = EcdsaKeyPair::from_pkcs8(&ECDSA_P256_SHA256_ASN1_SIGNING, pkcs8.as_ref(), &rng)
            .unwrap();
        Self { pair, rng }
    }

    fn sign(&self, msg: &[u8]) -> Vec<u8> {
        self.pair.sign(&self.rng, msg).unwrap().as_ref().to_vec()
    }

    fn header(&self) -> Header {
        Header {
            format: record::FORMAT.into(),
            file_id: record::hex(&[7u8; 16]),
            gateway: "site".into(),
            epoch_unix_ns: 1_800_000_000_000_000_000,
            public_key: record::hex(self.pair.public_key().as_ref()),
            certificate: record::hex(b"not a certificate"),
            extra: serde_json::json!({}),
        }
    }
}

const T0: u64 = 1_800_000_000_000_000_000;

/// A site recording in memory, its header written, signed by `key`.
fn writer(key: &Key) -> RecordWriter<Cursor<Vec<u8>>> {
    RecordWriter::create(
        Cursor::new(Vec::new()),
        [7u8; 16],
        &schema::SITE_CHANNELS,
        &key.header(),
        T0,
    )
    .unwrap()
}

/// A closed recording of `n` tick-like messages with a checkpoint every `every` messages.
fn recording(key: &Key, n: u64, every: u64) -> Vec<u8> {
    let mut w = writer(key);
    for i in 0..n {
        let t = T0 + i * 2_000_000;
        let topic = if i % 10 == 3 {
            topics::SITE_COMMAND
        } else {
            topics::SITE_TICK
        };
        let data = serde_json::to_vec(&serde_json::json!({"i": i, "pad": "x".repeat(64)})).unwrap();
        w.write(topic, t, &data).unwrap();
        if (i + 1) % every == 0 {
            w.checkpoint(t, &|m| key.sign(m)).unwrap();
        }
    }
    w.finish(T0 + n * 2_000_000, &|m| key.sign(m))
        .unwrap()
        .into_inner()
}

/// Offset of the DataEnd record (opcode 0x0F) of a closed file.
fn data_end(buf: &[u8]) -> usize {
    let footer = mcap::read::footer(buf).unwrap();
    footer.summary_start as usize - 13
}

#[test]
fn a_closed_recording_reads_back_and_verifies() {
    let key = Key::new();
    let buf = recording(&key, 1000, 100);
    let scan = record::scan(&buf);
    assert!(scan.closed);
    assert_eq!(scan.error, None);
    let ticks = scan
        .messages
        .iter()
        .filter(|m| m.topic == topics::SITE_TICK)
        .count();
    let commands = scan
        .messages
        .iter()
        .filter(|m| m.topic == topics::SITE_COMMAND)
        .count();
    assert_eq!((ticks, commands), (900, 100));
    // 10 checkpoints plus the final one.
    let chain = scan
        .messages
        .iter()
        .filter(|m| m.topic == topics::CHAIN)
        .count();
    assert_eq!(chain, 11);
    let v = record::verify(&buf);
    assert_eq!(v.integrity, Integrity::Intact, "{}", v.detail);
    assert_eq!(v.messages, 1001); // + the header
    assert_eq!(v.verified_messages, 1001);
    // The independent reader in the mcap crate agrees on the count (it reads the summary too).
    let summary = mcap::read::Summary::read(&buf).unwrap().unwrap();
    let stats = summary.stats.unwrap();
    assert_eq!(stats.message_count, 1001 + 11);
}

#[test]
fn every_cut_of_a_file_is_truncated_never_intact_and_keeps_checkpointed_data() {
    let key = Key::new();
    let full = recording(&key, 600, 50);
    let end = data_end(&full);
    let mut truncated = 0;
    for cut in (0..full.len()).step_by(97).chain([end, full.len() - 1]) {
        let v = record::verify(&full[..cut]);
        assert_ne!(v.integrity, Integrity::Intact, "cut at {cut}");
        if v.integrity == Integrity::Truncated {
            truncated += 1;
        }
        // Whatever verifies is a multiple of the checkpoint spacing (+ the header).
        assert!(v.verified_messages == 0 || (v.verified_messages - 1).is_multiple_of(50));
    }
    assert!(truncated > 0);
    // A cut just before the summary keeps every message and every checkpoint but the final one.
    let v = record::verify(&full[..end]);
    assert_eq!(v.integrity, Integrity::Truncated, "{}", v.detail);
    assert_eq!(v.verified_messages, 601);
}

#[test]
fn recover_makes_a_valid_file_from_a_crashed_one() {
    let key = Key::new();
    let full = recording(&key, 777, 100);
    // A file cut in the middle of a chunk, as a kill -9 during a write leaves it.
    let cut = data_end(&full) * 3 / 5;
    let crashed = &full[..cut];
    let before = record::verify(crashed);
    assert_eq!(before.integrity, Integrity::Truncated, "{}", before.detail);
    assert!(before.verified_messages >= 201, "{}", before.detail);
    let scan_before = record::scan(crashed);
    assert!(!scan_before.closed);
    let (out, rec) = record::recover(crashed, Cursor::new(Vec::new())).unwrap();
    let out = out.into_inner();
    assert_eq!(rec.messages as usize, scan_before.messages.len());
    let scan_after = record::scan(&out);
    assert!(scan_after.closed);
    assert_eq!(scan_after.error, None);
    assert_eq!(scan_after.messages, scan_before.messages);
    // The recovered file is valid MCAP (the crate's summary reader accepts it) and its chain
    // verifies up to the last checkpoint the crashed file had.
    assert!(mcap::read::Summary::read(&out).unwrap().is_some());
    let v = record::verify(&out);
    assert_eq!(v.integrity, Integrity::Truncated, "{}", v.detail);
    assert_eq!(v.verified_messages, before.verified_messages);
}

#[test]
fn a_flipped_byte_anywhere_fails_verification() {
    let key = Key::new();
    let buf = recording(&key, 300, 50);
    let mut failed = 0;
    for pos in (0..buf.len()).step_by(13) {
        let mut b = buf.clone();
        b[pos] ^= 0x20;
        let v = record::verify(&b);
        assert_ne!(
            v.integrity,
            Integrity::Intact,
            "flip at {pos} of {}",
            buf.len()
        );
        failed += 1;
    }
    assert!(failed > 100);
}

/// Rewrite a recording message by message (fresh CRCs, as a forger would), changing messages
/// with `edit`.
fn rewrite(
    buf: &[u8],
    mut edit: impl FnMut(usize, &mut record::RecordedMessage) -> bool,
) -> Vec<u8> {
    let scan = record::scan(buf);
    let mut w = mcap::WriteOptions::new()
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let mut ids = std::collections::HashMap::new();
    for c in &scan.channels {
        let (name, enc, data) = c.schema.clone().unwrap();
        let s = w.add_schema(&name, &enc, &data).unwrap();
        let id = w
            .add_channel(s, &c.topic, &c.message_encoding, &Default::default())
            .unwrap();
        ids.insert(c.topic.clone(), id);
    }
    for (i, mut m) in scan.messages.into_iter().enumerate() {
        if !edit(i, &mut m) {
            continue;
        }
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ids[&m.topic],
                sequence: i as u32,
                log_time: m.log_time,
                publish_time: m.log_time,
            },
            &m.data,
        )
        .unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

#[test]
fn a_forged_edit_with_valid_crcs_breaks_the_chain() {
    let key = Key::new();
    let buf = recording(&key, 300, 50);
    // Identity rewrite verifies: the chain does not depend on MCAP framing.
    let same = rewrite(&buf, |_, _| true);
    assert_eq!(record::verify(&same).integrity, Integrity::Intact);
    // Change one command's payload.
    let edited = rewrite(&buf, |i, m| {
        if i == 120 {
            m.data = m
                .data
                .iter()
                .map(|b| if *b == b'x' { b'y' } else { *b })
                .collect();
        }
        true
    });
    let v = record::verify(&edited);
    assert_eq!(v.integrity, Integrity::Altered, "{}", v.detail);
    // Remove one message.
    let removed = rewrite(&buf, |i, _| i != 200);
    assert_eq!(record::verify(&removed).integrity, Integrity::Altered);
    // Shift one message in time.
    let shifted = rewrite(&buf, |i, m| {
        if i == 42 {
            m.log_time += 1;
        }
        true
    });
    assert_eq!(record::verify(&shifted).integrity, Integrity::Altered);
    // Re-sign with another key: the embedded key no longer matches the signatures.
    let other = Key::new();
    let forged = recording(&other, 300, 50);
    let spliced = rewrite(&forged, |i, m| {
        if i == 0 {
            m.data = serde_json::to_vec(&key.header()).unwrap();
        }
        true
    });
    assert_eq!(record::verify(&spliced).integrity, Integrity::Altered);
}

/// A scripted session through `apply`, as the site runs it, returning the journal as JSON.
fn session_journal() -> (Vec<String>, Vec<serde_json::Value>) {
    let mut sup = supervisor();
    let session = SessionId(0xABCD);
    let mut journal = Vec::new();
    let mut events = Vec::new();
    let mut gate = gateway_core::gate::Gate::new();
    let mut run = |sup: &mut Supervisor, input: Input| -> Output {
        let output = apply(
            &mut gate,
            sup,
            &mut gateway_core::panel::Alarms::new(),
            &input,
        );
        journal.push(
            serde_json::to_string(&Entry {
                input,
                output: output.clone(),
            })
            .unwrap(),
        );
        while let Some(e) = sup.poll_event() {
            events.push(gateway_core::record::journal::event_value(&e));
        }
        output
    };
    let ms = |t: u64| Time::from_millis(t);
    run(
        &mut sup,
        Input::Session {
            at: ms(1),
            session,
            role: Role::Operator,
        },
    );
    run(&mut sup, Input::RequestAuthority { at: ms(1), session });
    run(
        &mut sup,
        Input::Staff {
            at: ms(1),
            action: StaffAction::Arm,
        },
    );
    let mut seq = 0;
    let mut q = None;
    for tick in 1..=1500u64 {
        let now = ms(2 * tick);
        if tick % 2 == 0 && tick < 1200 {
            seq += 1;
            let mut c = command(session, seq, now, tick > 50);
            c.guidewire = 0.5;
            if tick == 600 {
                c.twist[0] = f64::NAN; // a hostile value: refused, and recorded exactly
            }
            run(
                &mut sup,
                Input::Command {
                    at: now,
                    command: c,
                },
            );
            if tick == 700 {
                // Duplicate.
                run(
                    &mut sup,
                    Input::Command {
                        at: now,
                        command: c,
                    },
                );
            }
        }
        let measured = Measured {
            q,
            guidewire_current_a: 0.1,
            catheter_current_a: 0.1,
            driver_fault: false,
        };
        let out = run(
            &mut sup,
            Input::Tick {
                at: now,
                estop_pressed: tick == 1400,
                measured,
            },
        );
        if let Output::Tick { output, probe, .. } = out {
            q = Some(output.setpoint.q);
            if let Some(p) = probe {
                let (t2, t3) = reply_times(p.t1);
                let reply = ProbeReply { id: p.id, t2, t3 };
                run(
                    &mut sup,
                    Input::ProbeReply {
                        at: now + std::time::Duration::from_millis(20),
                        reply,
                    },
                );
            }
        }
        if tick % 33 == 0 {
            run(
                &mut sup,
                Input::Frame {
                    at: now,
                    plane: 0,
                    id: tick,
                },
            );
        }
    }
    (journal, events)
}

#[test]
fn replaying_a_journal_reproduces_every_output() {
    let (journal, events) = session_journal();
    // The session did something worth replaying.
    let accepted = journal
        .iter()
        .filter(|l| l.contains("\"decision\":{\"Accepted\""))
        .count();
    assert!(accepted > 400, "accepted {accepted}");
    assert!(journal.iter().any(|l| l.contains("\"NaN\"")));
    assert!(journal
        .iter()
        .any(|l| l.contains("invalid_value") || l.contains("InvalidValue")));
    assert!(events.len() >= 3, "{events:?}");
    let report = replay(&journal, &events);
    assert_eq!(report.diverged, 0, "{:#?}", report.divergences);
    assert_eq!(report.entries as usize, journal.len());
}

#[test]
fn replay_reports_an_altered_decision_and_a_missing_event() {
    let (mut journal, mut events) = session_journal();
    let i = journal
        .iter()
        .position(|l| l.contains("\"command\"") && l.contains("\"Accepted\""))
        .unwrap();
    let entry: Entry = serde_json::from_str(&journal[i]).unwrap();
    let altered = Entry {
        output: Output::Decision(gateway_core::supervisor::Decision::Rejected(
            gateway_core::supervisor::Rejection::TooOld,
        )),
        ..entry
    };
    journal[i] = serde_json::to_string(&altered).unwrap();
    events.remove(1);
    let report = replay(&journal, &events);
    assert!(report.diverged >= 2, "{report:#?}");
    assert_eq!(report.divergences[0].index as usize, i);
}

/// The allocator of this test binary, which can say the largest single allocation a closure
/// made on its own thread, and the most it held at once.
struct Watching;

/// What the watched thread allocated: the largest single allocation, the bytes it holds now
/// (less what it freed of what it held before) and the most at once.
#[derive(Clone, Copy)]
struct Watch {
    on: bool,
    largest: usize,
    held: isize,
    most: isize,
}

thread_local! {
    static WATCH: std::cell::Cell<Watch> = const {
        std::cell::Cell::new(Watch { on: false, largest: 0, held: 0, most: 0 })
    };
}

unsafe impl std::alloc::GlobalAlloc for Watching {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        let _ = WATCH.try_with(|w| {
            let mut now = w.get();
            if now.on {
                now.largest = now.largest.max(layout.size());
                now.held += layout.size() as isize;
                now.most = now.most.max(now.held);
                w.set(now);
            }
        });
        unsafe { std::alloc::System.alloc(layout) }
    }

    // `realloc` is the trait's own: an alloc, a copy and a dealloc, both counted here.
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        let _ = WATCH.try_with(|w| {
            let mut now = w.get();
            if now.on {
                now.held -= layout.size() as isize;
                w.set(now);
            }
        });
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
}

/// What `f` allocated on this thread: (the largest single allocation, the most held at once).
fn watch(f: impl FnOnce()) -> (usize, usize) {
    let off = Watch {
        on: false,
        largest: 0,
        held: 0,
        most: 0,
    };
    WATCH.with(|w| w.set(Watch { on: true, ..off }));
    f();
    WATCH.with(|w| {
        let seen = w.get();
        w.set(off);
        (seen.largest, seen.most.max(0) as usize)
    })
}

#[global_allocator]
static ALLOCATOR: Watching = Watching;

fn largest_allocation(f: impl FnOnce()) -> usize {
    watch(f).0
}

/// A closed recording of `mib` MiB of incompressible messages of 1 MiB (images, as far as
/// zstd is concerned), a checkpoint every 4, as the recorder closes a chunk at 1 s or 8 MiB.
fn image_recording(key: &Key, mib: u64) -> Vec<u8> {
    let mut w = writer(key);
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut image = vec![0u8; 1 << 20];
    for i in 0..mib {
        for b in image.chunks_mut(8) {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            b.copy_from_slice(&x.to_le_bytes()[..b.len()]);
        }
        let t = T0 + i * 66_000_000;
        w.write(topics::SITE_FLUORO_A, t, &image).unwrap();
        if (i + 1) % 4 == 0 {
            w.checkpoint(t, &|m| key.sign(m)).unwrap();
        }
    }
    w.finish(T0 + mib * 66_000_000, &|m| key.sign(m))
        .unwrap()
        .into_inner()
}

/// `record verify`, `info` and `replay` read a recording as they go (issue #13, defect 6: they
/// read the whole file into memory, and a day's recording is tens of GB of images). Measured as
/// a ratio in the same run: what verifying holds at once for a file ten times larger, against
/// the smaller one, and against `scan`, which keeps every message as verify did before.
#[test]
fn verifying_holds_a_chunk_at_a_time_whatever_the_files_size() {
    let key = Key::new();
    let small = image_recording(&key, 16);
    let big = image_recording(&key, 160);
    let verify = |buf: &[u8]| {
        watch(|| {
            let v = record::verify_from(buf);
            assert_eq!(v.integrity, Integrity::Intact, "{}", v.detail);
            assert_eq!(v.verified_messages, 1 + buf.len() as u64 / (1 << 20));
        })
        .1
    };
    let (held_small, held_big) = (verify(&small), verify(&big));
    let held_info = watch(|| {
        let info = record::info_from(&big[..]);
        assert_eq!(info.topics[topics::SITE_FLUORO_A].messages, 160);
    })
    .1;
    let held_scan = watch(|| assert!(record::scan(&big).closed)).1;
    let mib = |n: usize| n as f64 / f64::from(1 << 20);
    eprintln!(
        "held at once: verify {:.1} MiB of a {:.0} MiB file, {:.1} MiB of a {:.0} MiB one \
         (x{:.2}); info {:.1} MiB; scan {:.1} MiB",
        mib(held_small),
        mib(small.len()),
        mib(held_big),
        mib(big.len()),
        held_big as f64 / held_small as f64,
        mib(held_info),
        mib(held_scan),
    );
    // The measure sees what is held: scan keeps every message of the file.
    assert!(
        held_scan as f64 >= 0.95 * big.len() as f64,
        "scan held {held_scan}"
    );
    // Ten times the file, the same memory: a chunk and the reader's buffer, not the file.
    assert!(
        held_big as f64 <= 1.25 * held_small as f64,
        "verify held {held_big} for {} bytes, {held_small} for {}",
        big.len(),
        small.len()
    );
    assert!(held_big < big.len() / 8 && held_info < big.len() / 8);
}

/// A source that gives a few bytes at a time (as a pipe or a slow disk may), or fails part way.
struct Trickle<'a> {
    buf: &'a [u8],
    at: usize,
    fail_at: usize,
}

impl std::io::Read for Trickle<'_> {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        if self.at >= self.fail_at {
            return Err(std::io::Error::other("the disk went away"));
        }
        let n = (1 + self.at % 13)
            .min(out.len())
            .min(self.buf.len() - self.at)
            .min(self.fail_at - self.at);
        out[..n].copy_from_slice(&self.buf[self.at..self.at + n]);
        self.at += n;
        Ok(n)
    }
}

#[test]
fn reading_a_few_bytes_at_a_time_concludes_what_the_whole_file_does_and_a_failing_disk_is_said() {
    let key = Key::new();
    let full = recording(&key, 600, 50);
    let cut = &full[..data_end(&full) * 3 / 5];
    let mut flipped = full.clone();
    flipped[full.len() / 2] ^= 0x20;
    for (what, buf) in [("closed", &full[..]), ("cut", cut), ("flipped", &flipped)] {
        let trickle = || Trickle {
            buf,
            at: 0,
            fail_at: usize::MAX,
        };
        let whole = record::scan(buf);
        let mut messages = Vec::new();
        let end = record::read(trickle(), |item| {
            if let record::Item::Message(_, m) = item {
                messages.push(m);
            }
            std::ops::ControlFlow::Continue(())
        });
        assert_eq!(messages, whole.messages, "{what}");
        assert_eq!(
            (&end.error, end.closed),
            (&whole.error, whole.closed),
            "{what}"
        );
        let (a, b) = (record::verify(buf), record::verify_from(trickle()));
        assert_eq!(
            (a.integrity, a.verified_messages, &a.detail),
            (b.integrity, b.verified_messages, &b.detail),
            "{what}"
        );
    }
    assert!(record::scan(&full).closed && !record::scan(cut).closed);
    assert_eq!(record::verify(&flipped).integrity, Integrity::Altered);
    // A disk that fails half way: what was checkpointed before is authentic, and the report
    // says the file could not be read, not that it was cut or altered.
    let v = record::verify_from(Trickle {
        buf: &full,
        at: 0,
        fail_at: full.len() / 2,
    });
    assert_eq!(v.integrity, Integrity::Truncated, "{}", v.detail);
    assert!(
        v.detail.contains("reading the file: the disk went away"),
        "{}",
        v.detail
    );
    assert!(
        v.verified_messages > 50 && v.verified_messages < 601,
        "{}",
        v.detail
    );
}

/// What the fuzzer found (`core/fuzz`, target `recording`): a file with an uncompressed chunk
/// whose record runs past the chunk's end made mcap 0.26's reader overflow a subtraction; a
/// record whose string's length said 3.6 GB made its parser allocate that. Each input in
/// `fuzz/regressions/recording` is now a damaged file with a reason, for every reader.
#[test]
fn the_fuzzers_findings_are_damaged_files_with_a_reason_not_a_panic() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions/recording");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let buf = std::fs::read(&path).unwrap();
        let scan = record::scan(&buf);
        let error = scan.error.clone();
        assert!(error.is_some(), "{}: read as a sound file", path.display());
        // A string whose length claimed 3.6 GB in a record of 200 bytes: never allocated (mcap's
        // parser allocated it, then failed). No reader asks for more than a record's limit.
        let largest = largest_allocation(|| {
            let _ = record::scan(&buf);
            let _ = record::verify(&buf);
        });
        assert!(
            largest <= record::RECORD_LENGTH_LIMIT,
            "{}: an allocation of {largest} bytes",
            path.display()
        );
        let v = record::verify(&buf);
        assert_ne!(v.integrity, Integrity::Intact, "{}", path.display());
        assert!(record::recover(&buf, Cursor::new(Vec::new())).is_ok() || scan.messages.is_empty());
        n += 1;
    }
    assert!(n >= 1, "no regression inputs in {}", dir.display());
}
