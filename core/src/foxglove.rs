//! The live Foxglove WebSocket's protocol, sans-IO (issue #16): Foxglove's ws-protocol v1
//! (<https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md>), the server's side of it,
//! read-only.
//!
//! The server offers the recording's own channels ([`crate::record::ChannelSpec`]: the same
//! topics, encodings and schemas: JSON with JSON Schemas, and the images in protobuf with their
//! `FileDescriptorSet` in base64 as the spec's Advertise example has it), so a panel laid out on a
//! recording in Foxglove works on the live site and back. What this module decides, per client:
//! - what the server says first ([`server_info`], [`advertise`]);
//! - what a client's text message asks ([`Subscriptions::handle`]): `subscribe` and
//!   `unsubscribe` only. Anything else (client publishing, parameters, services) is refused with a
//!   status message, since the server declares none of those capabilities: nothing that arrives
//!   on this socket can reach the supervisor or anything else at the site;
//! - which messages go to that client, framed as the spec's binary Message Data
//!   ([`message_data`]).
//!
//! Limits (bad input gets a clear status and loses nothing; nothing grows without bound): one
//! subscription per channel and at most one per channel in all, so a client's table never holds
//! more than the channels offered; a text message over [`MAX_CLIENT_MESSAGE`] bytes is refused.

use std::collections::HashMap;

use serde::Deserialize;
use serde_json::json;

use crate::record::{ChannelSpec, Schema};

/// The WebSocket subprotocol a Foxglove client asks for, and the server answers with.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";

/// The largest text message a client may send: 64 KiB. A subscription to every channel the site
/// records is about 1 KiB; Foxglove sends nothing larger to a server without client publishing.
pub const MAX_CLIENT_MESSAGE: usize = 64 << 10;

/// The spec's binary opcode of Message Data (server → client).
pub const OP_MESSAGE_DATA: u8 = 0x01;

/// The channel id of `channels[i]`: `i + 1` (ids are the client's key to cached schemas; the
/// set never changes while the server runs).
pub fn channel_id(index: usize) -> u32 {
    index as u32 + 1
}

/// The first message to every client: `serverInfo`, with no optional capability (no client
/// publishing, parameters, services or time: the socket is read-only).
pub fn server_info(name: &str, session_id: &str) -> String {
    json!({
        "op": "serverInfo",
        "name": name,
        "capabilities": [],
        "metadata": {"read_only": "true"},
        "sessionId": session_id,
    })
    .to_string()
}

/// The second: every channel, with its encoding and schema (a binary schema in base64).
pub fn advertise(channels: &[ChannelSpec]) -> String {
    let channels: Vec<_> = channels
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let schema = match c.schema {
                Schema::Json(text) => text.to_string(),
                Schema::Protobuf(set) => {
                    use base64::Engine;
                    base64::engine::general_purpose::STANDARD.encode(set)
                }
            };
            json!({
                "id": channel_id(i),
                "topic": c.topic,
                "encoding": c.schema.message_encoding(),
                "schemaName": c.schema_name,
                "schema": schema,
                "schemaEncoding": c.schema.encoding(),
            })
        })
        .collect();
    json!({"op": "advertise", "channels": channels}).to_string()
}

/// A status message (level 0 info, 1 warning, 2 error).
pub fn status(level: u8, message: &str) -> String {
    json!({"op": "status", "level": level, "message": message}).to_string()
}

/// One message of subscription `subscription`, logged at `log_time_ns` (Unix ns, the
/// recording's log time): opcode, subscription id and time little-endian, then the payload.
pub fn message_data(subscription: u32, log_time_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(13 + payload.len());
    out.push(OP_MESSAGE_DATA);
    out.extend_from_slice(&subscription.to_le_bytes());
    out.extend_from_slice(&log_time_ns.to_le_bytes());
    out.extend_from_slice(payload);
    out
}

#[derive(Deserialize)]
struct Op {
    op: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Subscribe {
    #[allow(dead_code)]
    op: String,
    subscriptions: Vec<Wanted>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Wanted {
    id: u32,
    #[serde(rename = "channelId")]
    channel_id: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Unsubscribe {
    #[allow(dead_code)]
    op: String,
    #[serde(rename = "subscriptionIds")]
    subscription_ids: Vec<u32>,
}

/// One client's subscriptions: channel id → the client's subscription id.
#[derive(Debug, Default)]
pub struct Subscriptions {
    by_channel: HashMap<u32, u32>,
}

impl Subscriptions {
    /// The subscription of `channel`, if the client has one.
    pub fn of(&self, channel: u32) -> Option<u32> {
        self.by_channel.get(&channel).copied()
    }

    /// How many channels the client is subscribed to.
    pub fn len(&self) -> usize {
        self.by_channel.len()
    }

    /// Whether the client is subscribed to nothing.
    pub fn is_empty(&self) -> bool {
        self.by_channel.is_empty()
    }

    /// A text message from the client, with `channels` channels offered: the subscriptions it
    /// asks for are made (each one that cannot be is skipped and said), and the status messages
    /// to send back are returned (none when everything asked was done).
    pub fn handle(&mut self, text: &str, channels: usize) -> Vec<String> {
        if text.len() > MAX_CLIENT_MESSAGE {
            return vec![status(
                2,
                &format!(
                    "message of {} bytes refused (at most {MAX_CLIENT_MESSAGE})",
                    text.len()
                ),
            )];
        }
        let op = match serde_json::from_str::<Op>(text) {
            Ok(o) => o.op,
            Err(e) => return vec![status(2, &format!("not a protocol message: {e}"))],
        };
        match op.as_str() {
            "subscribe" => match serde_json::from_str::<Subscribe>(text) {
                Ok(s) => self.subscribe(&s.subscriptions, channels),
                Err(e) => vec![status(2, &format!("subscribe: {e}"))],
            },
            "unsubscribe" => match serde_json::from_str::<Unsubscribe>(text) {
                Ok(u) => self.unsubscribe(&u.subscription_ids),
                Err(e) => vec![status(2, &format!("unsubscribe: {e}"))],
            },
            other => vec![status(
                2,
                &format!(
                    "{other:?} refused: this server is read-only (subscribe and unsubscribe only)"
                ),
            )],
        }
    }

    fn subscribe(&mut self, wanted: &[Wanted], channels: usize) -> Vec<String> {
        let mut said = Vec::new();
        for w in wanted {
            if w.channel_id == 0 || w.channel_id as usize > channels {
                said.push(status(2, &format!("no channel {}", w.channel_id)));
            } else if self.by_channel.contains_key(&w.channel_id) {
                said.push(status(
                    1,
                    &format!("channel {} already subscribed", w.channel_id),
                ));
            } else if self.by_channel.values().any(|&id| id == w.id) {
                said.push(status(2, &format!("subscription id {} in use", w.id)));
            } else {
                self.by_channel.insert(w.channel_id, w.id);
            }
        }
        said
    }

    fn unsubscribe(&mut self, ids: &[u32]) -> Vec<String> {
        let mut said = Vec::new();
        for id in ids {
            let before = self.by_channel.len();
            self.by_channel.retain(|_, s| s != id);
            if self.by_channel.len() == before {
                said.push(status(1, &format!("no subscription {id}")));
            }
        }
        said
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::schema::SITE_CHANNELS;

    fn level(s: &str) -> u64 {
        serde_json::from_str::<serde_json::Value>(s).unwrap()["level"]
            .as_u64()
            .unwrap()
    }

    #[test]
    fn the_server_speaks_first_with_its_info_and_every_recorded_channel() {
        let info: serde_json::Value = serde_json::from_str(&server_info("site", "1")).unwrap();
        assert_eq!(info["op"], "serverInfo");
        assert_eq!(info["capabilities"], json!([]));
        let ad: serde_json::Value = serde_json::from_str(&advertise(&SITE_CHANNELS)).unwrap();
        let ch = ad["channels"].as_array().unwrap();
        assert_eq!(ch.len(), SITE_CHANNELS.len());
        for (i, (c, spec)) in ch.iter().zip(SITE_CHANNELS.iter()).enumerate() {
            assert_eq!(c["id"], json!(i + 1));
            assert_eq!(c["topic"], spec.topic);
            assert_eq!(c["schemaName"], spec.schema_name);
            let schema = c["schema"].as_str().unwrap();
            if spec.schema_name == "foxglove.CompressedImage" {
                // The images in protobuf, the descriptor set in base64.
                use base64::Engine;
                assert_eq!(
                    (&c["encoding"], &c["schemaEncoding"]),
                    (&json!("protobuf"), &json!("protobuf"))
                );
                let set = base64::engine::general_purpose::STANDARD
                    .decode(schema)
                    .unwrap();
                assert_eq!(set, crate::record::proto::COMPRESSED_IMAGE_SCHEMA);
            } else {
                assert_eq!(
                    (&c["encoding"], &c["schemaEncoding"]),
                    (&json!("json"), &json!("jsonschema"))
                );
                // The schema is a JSON Schema as a string, as the spec wants.
                let _: serde_json::Value = serde_json::from_str(schema).unwrap();
            }
        }
    }

    #[test]
    fn message_data_is_the_specs_binary_layout() {
        let m = message_data(7, 0x0102_0304_0506_0708, b"{}");
        assert_eq!(
            m,
            [0x01, 7, 0, 0, 0, 0x08, 0x07, 0x06, 0x05, 0x04, 0x03, 0x02, 0x01, b'{', b'}']
        );
    }

    #[test]
    fn subscriptions_are_made_and_ended_as_foxglove_asks() {
        let mut s = Subscriptions::default();
        let said = s.handle(
            r#"{"op":"subscribe","subscriptions":[{"id":0,"channelId":3},{"id":1,"channelId":5}]}"#,
            19,
        );
        assert!(said.is_empty(), "{said:?}");
        assert_eq!((s.of(3), s.of(5), s.of(4)), (Some(0), Some(1), None));
        assert!(s
            .handle(r#"{"op":"unsubscribe","subscriptionIds":[0]}"#, 19)
            .is_empty());
        assert_eq!((s.of(3), s.of(5)), (None, Some(1)));
        // After unsubscribing, the id may be used again.
        assert!(s
            .handle(
                r#"{"op":"subscribe","subscriptions":[{"id":0,"channelId":4}]}"#,
                19
            )
            .is_empty());
        assert_eq!(s.of(4), Some(0));
    }

    #[test]
    fn what_cannot_be_done_is_said_and_changes_nothing() {
        let mut s = Subscriptions::default();
        s.handle(
            r#"{"op":"subscribe","subscriptions":[{"id":9,"channelId":1}]}"#,
            2,
        );
        let cases = [
            ("not json", 2),
            (r#"{"no":"op"}"#, 2),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":0}]}"#,
                2,
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":3}]}"#,
                2,
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":1}]}"#,
                1,
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":9,"channelId":2}]}"#,
                2,
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":-1,"channelId":2}]}"#,
                2,
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":2,"x":1}]}"#,
                2,
            ),
            (r#"{"op":"unsubscribe","subscriptionIds":[5]}"#, 1),
            // What a server with client publishing, parameters or services would take.
            (r#"{"op":"advertise","channels":[]}"#, 2),
            (r#"{"op":"setParameters","parameters":[]}"#, 2),
            (r#"{"op":"callService"}"#, 2),
        ];
        for (text, want) in cases {
            let said = s.handle(text, 2);
            assert_eq!(said.len(), 1, "{text}: {said:?}");
            assert_eq!(level(&said[0]), want, "{text}: {said:?}");
            assert_eq!((s.len(), s.of(1), s.of(2)), (1, Some(9), None), "{text}");
        }
        let big = format!(
            r#"{{"op":"subscribe","subscriptions":[],"pad":"{}"}}"#,
            "x".repeat(MAX_CLIENT_MESSAGE)
        );
        assert!(s.handle(&big, 2)[0].contains("refused"));
    }

    #[test]
    fn a_client_holds_at_most_one_subscription_per_offered_channel() {
        let mut s = Subscriptions::default();
        for round in 0..50u32 {
            let subs: Vec<String> = (0..40u32)
                .map(|i| format!(r#"{{"id":{},"channelId":{}}}"#, round * 100 + i, i % 25))
                .collect();
            s.handle(
                &format!(
                    r#"{{"op":"subscribe","subscriptions":[{}]}}"#,
                    subs.join(",")
                ),
                19,
            );
            assert!(s.len() <= 19);
        }
        assert_eq!(s.len(), 19);
    }
}
