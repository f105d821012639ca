//! The session gate: who may open a session, the session-key table, the check of every
//! authenticated envelope.
//!
//! These used to be made in the site's shell, outside the journal (issue #12): a bad tag, an
//! unknown session or a malformed envelope never reached the recording, and `record replay`
//! could not re-derive them. Now the shell only moves bytes and time: a verified handshake comes
//! in as [`Gate::admit`] with the role the certificate carries, every envelope as
//! [`Gate::open`] with its raw bytes, and both go through the journal
//! ([`crate::record::journal::Input::Admit`], [`crate::record::journal::Input::Envelope`]), so
//! a replay re-derives every accept and every refusal from the recorded bytes.
//!
//! ## Invariants
//!
//! - Only `operator` and `observer` certificates open a session; any other role is refused,
//!   never mapped to a default (the shell had an `else Observer`).
//! - An envelope is delivered only if its session is in the table and its HMAC-SHA256 tag
//!   verifies under that session's key (constant-time, by ring); only then is its body decoded.
//! - The table is bounded ([`Gate::MAX_SESSIONS`]): a flood of handshakes cannot grow it, and
//!   one certificate holds at most half of it ([`Gate::MAX_SESSIONS_PER_CERTIFICATE`]), and a
//!   session from which nothing authenticated ever came is closed
//!   ([`Gate::NEVER_HEARD_CLOSE`]): a handshake alone cannot hold a place in the table. A full
//!   table is shared fairly ([`Gate::admit_protecting`]): a certificate with fewer sessions
//!   takes the newest of the one with the most, so keys whose sessions keep sending cannot
//!   hold it against another console, and the authority holder's session is never taken.
//! - A certificate on the site's revoked list opens nothing ([`Gate::with_revoked`]): one person's
//!   certificate is locked out without re-issuing everybody's.
//! - Where the site lists the operators credentialed to drive there ([`CertPolicy::operators`]),
//!   an operator certificate not on it opens nothing: a stroke network's CA issues every
//!   hospital's experts, and one hospital's credentialing is not another's (issue #18).
//! - A Hello opens at most one session, and only while its signed time is fresh
//!   ([`freshness`]): a captured Hello replayed is refused before the table is looked at, so
//!   replays cannot fill the table either. Only a Hello whose certificate may open a session
//!   (not revoked, credentialed, a role that opens) is remembered for that: a refused
//!   certificate asking again and again cannot fill the memory and hold off new sessions.
//!
//! Which session the clock probes go to is not the gate's: it is the authority holder's, and
//! the supervisor's clock follows authority ([`crate::latency::ClockSync::set_peer`]). (Until
//! issue #13 the gate routed them to the last operator admitted or the last to ask, so a second
//! console that merely started took them.)

pub mod budget;
pub mod freshness;
pub mod heard;
pub mod role;
mod types;

use std::collections::BTreeMap;

use crate::protocol::wire::{
    self, Authenticated, RemoteBody, RemoteToSite, SiteToRemote, WireError,
};
use crate::protocol::SessionId;
use crate::supervisor::Role;
use crate::time::Time;

pub use freshness::{Digest, Freshness, HelloStamp};
pub use role::CertRole;
pub use types::{Bytes, CertPolicy, GateCounts, Participant, Refusal, RosterCadence, SessionKey};

struct Entry {
    key: ring::hmac::Key,
    /// The site → remote key: what the site sends this session is sealed with it.
    down: ring::hmac::Key,
    role: CertRole,
    /// The fingerprint of the certificate that opened it.
    certificate: Digest,
    /// When it was admitted.
    admitted: Time,
    /// Its proctor messages' rate.
    proctor: crate::proctor::Bucket,
    /// How well it is heard.
    heard: heard::Heard,
    /// Its presence token went while it was still heard ([`Gate::keep_on_presence_loss`]).
    presence_gone: bool,
}

/// The session table and the envelope check.
#[derive(Default)]
pub struct Gate {
    sessions: BTreeMap<SessionId, Entry>,
    hellos: Freshness,
    policy: CertPolicy,
    counts: GateCounts,
}

impl Gate {
    /// Sessions open at once, at most (one operator, a backup console and proctors: 64 is far
    /// above any procedure's participants, and bounds what a handshake flood can hold).
    pub const MAX_SESSIONS: usize = 64;

    /// Sessions of one certificate open at once, at most: half of [`Self::MAX_SESSIONS`]. A
    /// session leaves the table on its goodbye, when its presence goes (the transport's lease,
    /// 2 s) or after [`Self::NEVER_HEARD_CLOSE`] if it never sent anything, and the site
    /// verifies a Hello in about 2.3 ms (docs/threat-model.md), so without this one client key
    /// could hold every place in the table. Half, not fewer: the development PKI has one
    /// observer certificate for every proctor (`certs create`), and the fan-out benchmark runs
    /// 32 observers of it on one site (docs/scale.md). With one certificate per person
    /// (MISSION.md) a site could go lower.
    pub const MAX_SESSIONS_PER_CERTIFICATE: usize = Self::MAX_SESSIONS / 2;

    /// A session from which no authenticated message came this long after its admission is
    /// closed: 10 s. A console sends its first command or beat as soon as it holds the Accept
    /// (every 200 ms at the least, [`heard`]), so a real one is heard one round trip later;
    /// 10 s is eight times the longest round trip the harness has measured (`satellite-lossy`,
    /// 1.27 s with 10 % loss) and five times the transport's lease. Until
    /// this, a session whose console never declared its presence token stayed in the table for
    /// good: one burst of Hellos held its places for the rest of the procedure.
    pub const NEVER_HEARD_CLOSE: std::time::Duration = std::time::Duration::from_secs(10);

    /// An empty gate.
    pub fn new() -> Self {
        // Every open session gets its tag in one sealed message.
        const { assert!(Self::MAX_SESSIONS <= wire::MAX_SEALED_FOR) };
        Self::default()
    }

    /// An empty gate that refuses the certificates whose SHA-256 fingerprints are `revoked`
    /// (the site's `network.revoked_certificates`).
    pub fn with_revoked(revoked: impl IntoIterator<Item = Digest>) -> Self {
        Self::with_policy(CertPolicy {
            revoked: revoked.into_iter().collect(),
            operators: None,
        })
    }

    /// An empty gate that admits by `policy` (revoked certificates, credentialed operators).
    pub fn with_policy(policy: CertPolicy) -> Self {
        Self {
            policy,
            ..Self::new()
        }
    }

    /// A handshake verified a certificate of `role` in the Hello `hello`, at site time `at`,
    /// and derived `key` (remote → site) and `down_key` (site → remote) for `session`: open
    /// it, or say why not. Returns the role the supervisor knows the session by.
    pub fn admit(
        &mut self,
        at: Time,
        session: SessionId,
        role: CertRole,
        keys: (&SessionKey, &SessionKey),
        hello: &HelloStamp,
    ) -> Result<Role, Refusal> {
        self.admit_protecting(at, session, role, keys, hello, &[])
            .map(|(role, _)| role)
    }

    /// [`Self::admit`], making room in a full table by fair share: when every place is taken,
    /// a certificate with fewer sessions open than another's takes the newest session of the
    /// certificate with the most, provided that one still has more than the newcomer's after
    /// (so two flooding keys cannot hold the table against a third, and a re-admitted flooder
    /// never takes a place back from a console with fewer). No session in `protect` (the
    /// authority holder, the pending request) is ever taken. Returns the role and the session
    /// closed to make room, if one was; the caller closes it in the supervisor
    /// ([`crate::record::journal::apply`]).
    pub fn admit_protecting(
        &mut self,
        at: Time,
        session: SessionId,
        role: CertRole,
        (key, down_key): (&SessionKey, &SessionKey),
        hello: &HelloStamp,
        protect: &[SessionId],
    ) -> Result<(Role, Option<SessionId>), Refusal> {
        // Who it is first, then whether the Hello is fresh: only a Hello that could open a
        // session is remembered, so a revoked, uncredentialed or staff certificate asking again
        // and again cannot fill the freshness memory and hold off everybody else's sessions.
        let result = self
            .policy
            .check(role, &hello.certificate)
            .and_then(|()| Self::may_open(role))
            .and_then(|sup_role| self.hellos.check(at, hello).map(|()| sup_role))
            .and_then(|sup_role| {
                self.try_admit(
                    at,
                    session,
                    (role, hello.certificate),
                    sup_role,
                    (key, down_key),
                    protect,
                )
            });
        match result {
            Err(Refusal::ReplayedHello) => {
                self.counts.admissions_refused += 1;
                self.counts.replayed_hellos += 1;
            }
            Err(_) => self.counts.admissions_refused += 1,
            Ok(_) => {}
        }
        result
    }

    /// The role the supervisor knows a session of certificate role `role` by, if it may open one.
    fn may_open(role: CertRole) -> Result<Role, Refusal> {
        match role {
            CertRole::Operator => Ok(Role::Operator),
            CertRole::Observer => Ok(Role::Observer),
            CertRole::Site | CertRole::Staff | CertRole::Router => {
                Err(Refusal::RoleMayNotOpen(role))
            }
        }
    }

    fn try_admit(
        &mut self,
        at: Time,
        session: SessionId,
        (role, certificate): (CertRole, Digest),
        sup_role: Role,
        (key, down_key): (&SessionKey, &SessionKey),
        protect: &[SessionId],
    ) -> Result<(Role, Option<SessionId>), Refusal> {
        if self.sessions.contains_key(&session) {
            return Err(Refusal::DuplicateSession);
        }
        let of_certificate = self
            .sessions
            .values()
            .filter(|e| e.certificate == certificate)
            .count();
        if of_certificate >= Self::MAX_SESSIONS_PER_CERTIFICATE {
            return Err(Refusal::CertificateSessions);
        }
        let mut evicted = None;
        if self.sessions.len() >= Self::MAX_SESSIONS {
            let victim = self
                .fair_share_victim(of_certificate, protect)
                .ok_or(Refusal::TableFull)?;
            self.sessions.remove(&victim);
            self.counts.evicted += 1;
            evicted = Some(victim);
        }
        self.sessions.insert(
            session,
            Entry {
                key: key.hmac(),
                down: down_key.hmac(),
                role,
                certificate,
                admitted: at,
                proctor: crate::proctor::Bucket::default(),
                heard: heard::Heard::new(heard::Pace::of(role)),
                presence_gone: false,
            },
        );
        Ok((sup_role, evicted))
    }

    /// The session a newcomer whose certificate has `newcomer` sessions open may take in a
    /// full table: the newest unprotected session of the certificate with the most open (the
    /// lowest fingerprint among equals), if that certificate has at least `newcomer + 2`.
    fn fair_share_victim(&self, newcomer: usize, protect: &[SessionId]) -> Option<SessionId> {
        let mut open: BTreeMap<Digest, usize> = BTreeMap::new();
        for e in self.sessions.values() {
            *open.entry(e.certificate).or_default() += 1;
        }
        let (certificate, most) = open
            .iter()
            .filter(|(c, _)| {
                self.sessions
                    .iter()
                    .any(|(s, e)| e.certificate == **c && !protect.contains(s))
            })
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))?;
        if *most < newcomer + 2 {
            return None;
        }
        self.sessions
            .iter()
            .filter(|(s, e)| e.certificate == *certificate && !protect.contains(s))
            .max_by_key(|(s, e)| (e.admitted, **s))
            .map(|(s, _)| *s)
    }

    /// Check one envelope as it arrived at `at`: known session, valid tag, decodable body. A
    /// Goodbye closes the session in the table; anything else authenticated counts as the
    /// session heard ([`heard`]).
    pub fn open(&mut self, at: Time, bytes: &[u8]) -> Result<Authenticated, Refusal> {
        let result = self.check(bytes);
        match &result {
            Ok(a) => {
                if matches!(a.body, RemoteBody::Goodbye) {
                    self.close(a.session);
                } else if let Some(e) = self.sessions.get_mut(&a.session) {
                    let seq = match &a.body {
                        RemoteBody::Command(c) => Some(c.seq),
                        _ => None,
                    };
                    e.heard.on_message(at, seq);
                }
            }
            Err(Refusal::BadTag) => self.counts.bad_tags += 1,
            Err(Refusal::UnknownSession) => self.counts.unknown_sessions += 1,
            Err(_) => self.counts.malformed += 1,
        }
        result
    }

    /// Check one envelope that arrived on the proctor key at `at`: known session, valid tag, a
    /// proctor message within its limits, allowed for the session's role, within the session's
    /// rate. The message to relay to every console, numbered; none for an observer console's
    /// beat ([`RemoteBody::Beat`]), which only counts the console as heard.
    pub fn open_proctor(
        &mut self,
        at: Time,
        bytes: &[u8],
    ) -> Result<Option<crate::proctor::Relayed>, crate::proctor::ProctorRefusal> {
        use crate::proctor::{ProctorRefusal, Relayed};
        let result = self
            .check(bytes)
            .map_err(ProctorRefusal::Gate)
            .and_then(|a| {
                let entry = self
                    .sessions
                    .get_mut(&a.session)
                    .ok_or(ProctorRefusal::Gate(Refusal::UnknownSession))?;
                let msg = match a.body {
                    RemoteBody::Beat { seq } => {
                        entry.heard.on_message(at, Some(seq));
                        return Ok(None);
                    }
                    RemoteBody::Proctor(msg) => msg,
                    _ => return Err(ProctorRefusal::WrongKey),
                };
                entry.heard.on_message(at, None);
                msg.check()?;
                msg.allowed_for(entry.role)?;
                if !entry.proctor.take(at) {
                    return Err(ProctorRefusal::RateLimited);
                }
                Ok(Some(Relayed {
                    seq: self.counts.proctor_relayed + 1,
                    at_ns: at.as_nanos(),
                    author: crate::panel::short(a.session),
                    role: entry.role,
                    msg,
                }))
            });
        match &result {
            Ok(Some(_)) => self.counts.proctor_relayed += 1,
            Ok(None) => {}
            Err(_) => self.counts.proctor_refused += 1,
        }
        result
    }

    fn check(&self, bytes: &[u8]) -> Result<Authenticated, Refusal> {
        let session = wire::envelope_session(bytes).map_err(|_| Refusal::Malformed)?;
        let entry = self.sessions.get(&session).ok_or(Refusal::UnknownSession)?;
        wire::verify_tag(&entry.key, bytes).map_err(|e| match e {
            WireError::BadTag => Refusal::BadTag,
            _ => Refusal::Malformed,
        })?;
        match wire::decode_remote_to_site(bytes) {
            Ok(RemoteToSite::Authenticated(a)) if a.session == session => Ok(a),
            _ => Err(Refusal::Undecodable),
        }
    }

    /// `msg` sealed for every open session (the state for the consoles): each can check that
    /// the site sent it, none can forge it for another, and only sessions the site admitted
    /// can read it (encrypted by `cipher` under the run key: [`wire::seal`]).
    pub fn seal_for_all(&self, msg: &SiteToRemote, cipher: &mut crate::secret::Sealer) -> Vec<u8> {
        wire::seal(
            msg,
            self.sessions.iter().map(|(s, e)| (*s, &e.down)),
            cipher,
        )
    }

    /// `msg` sealed for every open session but the observers' (the state, the participants
    /// list, relayed proctor messages: observers take them signed once for all of them,
    /// `protocol::signed`, so that their number does not grow every message by a tag each).
    pub fn seal_for_all_but_observers(
        &self,
        msg: &SiteToRemote,
        cipher: &mut crate::secret::Sealer,
    ) -> Vec<u8> {
        wire::seal(
            msg,
            self.sessions
                .iter()
                .filter(|(_, e)| e.role != CertRole::Observer)
                .map(|(s, e)| (*s, &e.down)),
            cipher,
        )
    }

    /// `msg` sealed for `session` alone (its clock probe), if that session is open.
    pub fn seal_for(
        &self,
        session: SessionId,
        msg: &SiteToRemote,
        cipher: &mut crate::secret::Sealer,
    ) -> Option<Vec<u8>> {
        let entry = self.sessions.get(&session)?;
        Some(wire::seal(msg, [(session, &entry.down)], cipher))
    }

    /// A session ended (goodbye or lost presence). Returns whether it was open.
    pub fn close(&mut self, session: SessionId) -> bool {
        self.sessions.remove(&session).is_some()
    }

    /// A session's presence token vanished at `at`: whether the session is kept open because
    /// it is still heard (an authenticated message within its pace's `silent_after`:
    /// [`heard::SILENT_AFTER`] for a console that commands, five beats for an observer).
    ///
    /// Presence is not authenticated: the ACL lets every participant hold tokens under the
    /// site's presence prefix, and through a router the site cannot tell whose token went
    /// (issue #13, defect 3: "only its own owner (or the site) can end it"). What a console
    /// cannot forge for another is its authenticated heartbeat, so presence alone ends only a
    /// session that has already gone quiet: a console that really died or lost its link fell
    /// silent before its transport's lease (2 s) let its token go, and closes at once; one whose
    /// token was spoofed away keeps its session for as long as it is heard, and is closed by
    /// [`Self::close_absent`] once it is not. False for an unknown or silent session (the
    /// caller closes it as before).
    pub fn keep_on_presence_loss(&mut self, at: Time, session: SessionId) -> bool {
        let Some(e) = self.sessions.get_mut(&session) else {
            return false;
        };
        if e.heard.silent(at) {
            return false;
        }
        e.presence_gone = true;
        self.counts.presence_kept += 1;
        true
    }

    /// Close the sessions whose presence went while they were heard and that have since fallen
    /// silent, as of `at`, and return them (the supervisor closes them too:
    /// `record::journal::tick`).
    pub fn close_absent(&mut self, at: Time) -> Vec<SessionId> {
        let gone = self.close_where(|e| e.presence_gone && e.heard.silent(at));
        self.counts.absent_closed += gone.len() as u64;
        gone
    }

    /// A session heard before and silent this long since is closed whatever its presence
    /// says: 10 s, [`Self::NEVER_HEARD_CLOSE`], five times the transport's lease. Every console
    /// sends at least five authenticated messages a second ([`heard`]), so this is a console
    /// that is gone; its presence token normally went 2 s after its last message, but the ACL
    /// lets any participant declare a token under any session's presence key, and zenoh reports
    /// a key gone only with its last token, so a token held for a dead session kept it in the
    /// table (and its authority with staff's stopped arm) for good.
    pub const SILENT_CLOSE: std::time::Duration = Self::NEVER_HEARD_CLOSE;

    /// Close the sessions heard before and silent for [`Self::SILENT_CLOSE`] as of `at`, and
    /// return them (the supervisor closes them too: `record::journal::tick`).
    pub fn close_long_silent(&mut self, at: Time) -> Vec<SessionId> {
        let quiet = self.close_where(|e| {
            e.heard
                .last()
                .is_some_and(|l| at.saturating_since(l) >= Self::SILENT_CLOSE)
        });
        self.counts.silent_closed += quiet.len() as u64;
        quiet
    }

    /// Close the sessions from which nothing authenticated came within
    /// [`Self::NEVER_HEARD_CLOSE`] of their admission, as of `at`, and return them (the
    /// supervisor closes them too: `record::journal::tick`).
    pub fn close_never_heard(&mut self, at: Time) -> Vec<SessionId> {
        let quiet = self.close_where(|e| {
            !e.heard.ever() && at.saturating_since(e.admitted) >= Self::NEVER_HEARD_CLOSE
        });
        self.counts.never_heard_closed += quiet.len() as u64;
        quiet
    }

    /// Remove the sessions `gone` says, and return them in session-id order.
    fn close_where(&mut self, gone: impl Fn(&Entry) -> bool) -> Vec<SessionId> {
        let closed: Vec<SessionId> = self
            .sessions
            .iter()
            .filter(|(_, e)| gone(e))
            .map(|(s, _)| *s)
            .collect();
        for s in &closed {
            self.sessions.remove(s);
        }
        closed
    }

    /// The role of an open session.
    pub fn role(&self, session: SessionId) -> Option<CertRole> {
        self.sessions.get(&session).map(|e| e.role)
    }

    /// The open sessions and their roles, in session-id order.
    pub fn sessions(&self) -> impl Iterator<Item = (SessionId, CertRole)> + '_ {
        self.sessions.iter().map(|(s, e)| (*s, e.role))
    }

    /// Every open session as the participants list shows it at `now`: its role, whether it
    /// holds `authority` or is the `pending` request, how well it is heard, and for the holder
    /// the round-trip time the site measures (`rtt`).
    pub fn roster(
        &mut self,
        now: Time,
        authority: crate::supervisor::Authority,
        pending: Option<SessionId>,
        rtt: Option<std::time::Duration>,
    ) -> Vec<Participant> {
        use crate::supervisor::Authority;
        self.sessions
            .iter_mut()
            .map(|(s, e)| {
                let holds = authority == Authority::Remote(*s);
                Participant {
                    session: crate::panel::short(*s),
                    role: e.role,
                    holds_authority: holds,
                    requests_authority: pending == Some(*s),
                    health: e.heard.health(now),
                    rtt_ms: rtt.filter(|_| holds).map(|d| d.as_secs_f32() * 1e3),
                }
            })
            .collect()
    }

    /// Sessions open now.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    /// Whether no session is open.
    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }

    /// What the gate counted.
    pub fn counts(&self) -> GateCounts {
        GateCounts {
            hellos_forgotten: self.hellos.evicted(),
            ..self.counts
        }
    }
}

#[cfg(test)]
mod tests;
