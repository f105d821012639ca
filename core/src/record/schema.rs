//! Channel declarations and their schemas.
//!
//! Foxglove decodes `json` messages whose channel has a `jsonschema` schema, and `protobuf` ones
//! from the `FileDescriptorSet` the schema holds; its own schemas (`foxglove.FrameTransforms`,
//! `foxglove.Log` in JSON, `foxglove.CompressedImage` in protobuf so that images are stored as
//! bytes: [`proto`]) are matched by name, so the 3D, Log and Image panels work on a recording
//! directly
//! (<https://docs.foxglove.dev/docs/visualization/message-schemas/introduction>). Our own channels
//! use descriptive schemas of the serde form of the core types (documented in
//! `docs/recording.md`).

use super::{proto, topics, ChannelSpec, Schema};

macro_rules! time {
    () => {
        r#"{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}}"#
    };
}

/// A journal channel: `{input, output}` of one supervisor or gate call.
macro_rules! entry {
    ($topic:expr, $title:literal, $desc:literal) => {
        ChannelSpec {
            topic: $topic,
            schema_name: $title,
            schema: Schema::Json(concat!(
                r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":""#,
                $title,
                r#"","description":""#,
                $desc,
                r#"","type":"object","required":["input","output"],"properties":{"input":{"type":"object","description":"the supervisor call (gateway_core::record::journal::Input)"},"output":{"description":"what it returned (gateway_core::record::journal::Output)"}}}"#
            )),
        }
    };
}

/// A `foxglove.Log` channel (events and security records).
const fn log(topic: &'static str) -> ChannelSpec {
    ChannelSpec {
        topic,
        schema_name: "foxglove.Log",
        schema: Schema::Json(LOG_SCHEMA),
    }
}

/// A `foxglove.CompressedImage` channel (fluoroscopy images), in protobuf: the image bytes as
/// they are ([`proto`]).
const fn image(topic: &'static str) -> ChannelSpec {
    ChannelSpec {
        topic,
        schema_name: "foxglove.CompressedImage",
        schema: Schema::Protobuf(proto::COMPRESSED_IMAGE_SCHEMA),
    }
}

/// [`topics::SESSION`].
pub const SESSION: ChannelSpec = ChannelSpec {
    topic: topics::SESSION,
    schema_name: "tsg.RecordHeader",
    schema: Schema::Json(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tsg.RecordHeader","type":"object","required":["format","file_id","gateway","epoch_unix_ns","public_key","certificate","extra"],"properties":{"format":{"type":"string"},"file_id":{"type":"string"},"gateway":{"type":"string"},"epoch_unix_ns":{"type":"integer"},"public_key":{"type":"string"},"certificate":{"type":"string"},"extra":{"type":"object"}}}"#,
    ),
};

/// [`topics::CHAIN`].
pub const CHAIN: ChannelSpec = ChannelSpec {
    topic: topics::CHAIN,
    schema_name: "tsg.Checkpoint",
    schema: Schema::Json(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tsg.Checkpoint","type":"object","required":["count","head","final","signature"],"properties":{"count":{"type":"integer"},"head":{"type":"string"},"final":{"type":"boolean"},"signature":{"type":"string"}}}"#,
    ),
};

/// [`topics::GAP`].
pub const GAP: ChannelSpec = ChannelSpec {
    topic: topics::GAP,
    schema_name: "tsg.RecordGap",
    schema: Schema::Json(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tsg.RecordGap","type":"object","properties":{"dropped_bulk":{"type":"integer","description":"frames and poses dropped (disk slow) since the last gap record"},"lost_critical":{"type":"integer","description":"commands, decisions, state or events lost (queue overflow) since the last gap record"},"unserializable":{"type":"integer","description":"records that could not be serialized since the last gap record"},"reason":{"type":"string"}}}"#,
    ),
};

/// Site [`topics::SITE_COMMAND`].
pub const SITE_COMMAND: ChannelSpec = entry!(
    topics::SITE_COMMAND,
    "tsg.CommandEntry",
    "a command received and the supervisor's decision"
);

/// Site [`topics::SITE_GATE`].
pub const SITE_GATE: ChannelSpec = entry!(
    topics::SITE_GATE,
    "tsg.GateEntry",
    "an envelope the session gate refused: its bytes and the refusal"
);

/// Site [`topics::SITE_TICK`].
pub const SITE_TICK: ChannelSpec = entry!(
    topics::SITE_TICK,
    "tsg.TickEntry",
    "one control tick: measured input, setpoint, status, probe"
);

/// Site [`topics::SITE_SESSION`].
pub const SITE_SESSION: ChannelSpec = entry!(
    topics::SITE_SESSION,
    "tsg.SessionEntry",
    "session registration, close, authority request"
);

/// Site [`topics::SITE_STAFF`].
pub const SITE_STAFF: ChannelSpec = entry!(
    topics::SITE_STAFF,
    "tsg.StaffEntry",
    "a staff action and its outcome; the panel's alarms judged, acknowledged; an x-ray pause"
);

/// Site [`topics::SITE_LATENCY`].
pub const SITE_LATENCY: ChannelSpec = entry!(
    topics::SITE_LATENCY,
    "tsg.LatencyEntry",
    "a probe reply and the RTT and clock offset computed from it"
);

/// Site [`topics::SITE_FRAME`].
pub const SITE_FRAME: ChannelSpec = entry!(
    topics::SITE_FRAME,
    "tsg.FrameEntry",
    "a fluoroscopy frame captured (plane, id, capture time)"
);

const LOG_SCHEMA: &str = concat!(
    r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"foxglove.Log","type":"object","properties":{"timestamp":"#,
    time!(),
    r#","level":{"type":"integer","enum":[0,1,2,3,4,5]},"message":{"type":"string"},"name":{"type":"string"},"file":{"type":"string"},"line":{"type":"integer","minimum":0},"event":{"description":"the structured event (gateway_core::supervisor::Event or a security record)"}}}"#
);

/// Site [`topics::SITE_EVENT`] (`foxglove.Log` with the structured event under `event`).
pub const SITE_EVENT: ChannelSpec = log(topics::SITE_EVENT);

/// Site [`topics::SITE_SECURITY`] (`foxglove.Log`).
pub const SITE_SECURITY: ChannelSpec = log(topics::SITE_SECURITY);

/// [`topics::TF`]: `foxglove.FrameTransforms`.
pub const TF: ChannelSpec = ChannelSpec {
    topic: topics::TF,
    schema_name: "foxglove.FrameTransforms",
    schema: Schema::Json(concat!(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"foxglove.FrameTransforms","type":"object","properties":{"transforms":{"type":"array","items":{"title":"foxglove.FrameTransform","type":"object","properties":{"timestamp":"#,
        time!(),
        r#","parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},"translation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"rotation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}}}}"#
    )),
};

/// Remote [`topics::REMOTE_COMMAND`].
pub const REMOTE_COMMAND: ChannelSpec = ChannelSpec {
    topic: topics::REMOTE_COMMAND,
    schema_name: "tsg.SentCommand",
    schema: Schema::Json(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tsg.SentCommand","type":"object","properties":{"command":{"type":"object","description":"gateway_core::protocol::remote_to_site::TeleopCommand"}}}"#,
    ),
};

/// Remote [`topics::REMOTE_SITE_STATE`].
pub const REMOTE_SITE_STATE: ChannelSpec = ChannelSpec {
    topic: topics::REMOTE_SITE_STATE,
    schema_name: "tsg.SiteState",
    schema: Schema::Json(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tsg.SiteState","type":"object","description":"gateway_core::protocol::wire::SiteState as received"}"#,
    ),
};

/// Remote [`topics::REMOTE_LATENCY`].
pub const REMOTE_LATENCY: ChannelSpec = ChannelSpec {
    topic: topics::REMOTE_LATENCY,
    schema_name: "tsg.RemoteLatency",
    schema: Schema::Json(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tsg.RemoteLatency","type":"object","properties":{"probe_id":{"type":"integer"},"control_rtt_ms":{"type":"number"}}}"#,
    ),
};

/// Remote [`topics::REMOTE_EVENT`].
pub const REMOTE_EVENT: ChannelSpec = log(topics::REMOTE_EVENT);

/// Remote [`topics::REMOTE_FRAME`].
pub const REMOTE_FRAME: ChannelSpec = ChannelSpec {
    topic: topics::REMOTE_FRAME,
    schema_name: "tsg.ShownFrame",
    schema: Schema::Json(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tsg.ShownFrame","type":"object","properties":{"plane":{"type":"integer"},"id":{"type":"integer"},"bytes":{"type":"integer"},"age_ms":{"type":"number","description":"capture to shown, on the remote's estimate of site time"}}}"#,
    ),
};

/// Site [`topics::SITE_FLUORO_A`].
pub const SITE_FLUORO_A: ChannelSpec = image(topics::SITE_FLUORO_A);

/// Site [`topics::SITE_FLUORO_B`].
pub const SITE_FLUORO_B: ChannelSpec = image(topics::SITE_FLUORO_B);

/// Site [`topics::SITE_ROADMAP`].
pub const SITE_ROADMAP: ChannelSpec = image(topics::SITE_ROADMAP);

/// [`topics::SITE_PROCTOR`].
pub const SITE_PROCTOR: ChannelSpec = entry!(
    topics::SITE_PROCTOR,
    "tsg.ProctorEntry",
    "a proctor message through the site's gate: the envelope, and the message relayed or why it was refused"
);

/// [`topics::SITE_PANEL`] (`foxglove.Log`).
pub const SITE_PANEL: ChannelSpec = log(topics::SITE_PANEL);

/// [`topics::PROCTOR_CHAT`] (`foxglove.Log`: name is the author's role and session).
pub const PROCTOR_CHAT: ChannelSpec = log(topics::PROCTOR_CHAT);

/// `foxglove.ImageAnnotations` (telestration on a plane, in its pixels).
const fn annotations(topic: &'static str) -> ChannelSpec {
    ChannelSpec {
        topic,
        schema_name: "foxglove.ImageAnnotations",
        schema: Schema::Json(IMAGE_ANNOTATIONS),
    }
}

const IMAGE_ANNOTATIONS: &str = concat!(
    r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"foxglove.ImageAnnotations","type":"object","properties":{"circles":{"type":"array","items":{"type":"object","properties":{"timestamp":"#,
    time!(),
    r#","position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"}}},"diameter":{"type":"number"},"thickness":{"type":"number"},"fill_color":{"type":"object"},"outline_color":{"type":"object"}}}},"points":{"type":"array","items":{"type":"object","properties":{"timestamp":"#,
    time!(),
    r#","type":{"type":"integer","description":"1 points, 2 line loop, 3 line strip, 4 line list"},"points":{"type":"array","items":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"}}}},"outline_color":{"type":"object"},"outline_colors":{"type":"array"},"fill_color":{"type":"object"},"thickness":{"type":"number"}}}},"texts":{"type":"array","items":{"type":"object","properties":{"timestamp":"#,
    time!(),
    r#","position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"}}},"text":{"type":"string"},"font_size":{"type":"number"},"text_color":{"type":"object"},"background_color":{"type":"object"}}}}}}"#
);

/// [`topics::PROCTOR_ANNOTATIONS_A`].
pub const PROCTOR_ANNOTATIONS_A: ChannelSpec = annotations(topics::PROCTOR_ANNOTATIONS_A);

/// [`topics::PROCTOR_ANNOTATIONS_B`].
pub const PROCTOR_ANNOTATIONS_B: ChannelSpec = annotations(topics::PROCTOR_ANNOTATIONS_B);

/// [`topics::ROBOT_DESCRIPTION`]: the URDF as a `std_msgs/String`.
pub const ROBOT_DESCRIPTION: ChannelSpec = ChannelSpec {
    topic: topics::ROBOT_DESCRIPTION,
    schema_name: "std_msgs/String",
    schema: Schema::Json(
        r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"std_msgs/String","type":"object","properties":{"data":{"type":"string","description":"the arm's URDF (gateway_core::kinematics::urdf)"}}}"#,
    ),
};

/// Everything the site records: its channels are declared when the recording starts, the
/// proctoring ones included, so a run without any chat still has them (issue #15).
pub const SITE_CHANNELS: [ChannelSpec; 19] = [
    SITE_COMMAND,
    SITE_GATE,
    SITE_TICK,
    SITE_EVENT,
    SITE_SESSION,
    SITE_STAFF,
    SITE_LATENCY,
    SITE_FRAME,
    SITE_SECURITY,
    TF,
    ROBOT_DESCRIPTION,
    SITE_FLUORO_A,
    SITE_FLUORO_B,
    SITE_ROADMAP,
    SITE_PANEL,
    SITE_PROCTOR,
    PROCTOR_CHAT,
    PROCTOR_ANNOTATIONS_A,
    PROCTOR_ANNOTATIONS_B,
];

/// Everything the remote records.
pub const REMOTE_CHANNELS: [ChannelSpec; 5] = [
    REMOTE_COMMAND,
    REMOTE_SITE_STATE,
    REMOTE_LATENCY,
    REMOTE_EVENT,
    REMOTE_FRAME,
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schema_is_json_but_the_images_protobuf() {
        let all = SITE_CHANNELS
            .iter()
            .chain(&REMOTE_CHANNELS)
            .chain(&[SESSION, CHAIN, GAP]);
        let mut images = Vec::new();
        for c in all {
            match c.schema {
                Schema::Json(text) => {
                    let v: serde_json::Value =
                        serde_json::from_str(text).unwrap_or_else(|e| panic!("{}: {e}", c.topic));
                    assert_eq!(v["title"], c.schema_name, "{}", c.topic);
                }
                Schema::Protobuf(set) => {
                    assert_eq!(c.schema_name, "foxglove.CompressedImage");
                    assert_eq!(set, proto::COMPRESSED_IMAGE_SCHEMA);
                    images.push(c.topic);
                }
            }
        }
        assert_eq!(
            images,
            [
                topics::SITE_FLUORO_A,
                topics::SITE_FLUORO_B,
                topics::SITE_ROADMAP
            ]
        );
    }
}
