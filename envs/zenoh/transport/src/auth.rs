//! Peer authentication: session keys from a handshake, message tags, and an optional
//! shared secret for a deployment (docs/PROTOCOL.md, "Sessions" and "Threat model").
//!
//! Two wmrun peers that start working together (an agent opening a simulator, a worker joining
//! a learner) run one handshake:
//!
//! 1. The initiator draws a fresh [`Nonce`] and sends a [`Hello`]: the nonce and a proof,
//!    `HMAC(base, "hello" | label | context | id | nonce)`.
//! 2. The responder checks the proof, draws its own nonce and answers with an [`Accept`]: the
//!    nonce and `HMAC(base, "accept" | ... | both nonces)`; both sides derive the
//!    [`SessionKey`] `HMAC(base, "session" | ... | both nonces)`. The key itself never
//!    travels.
//! 3. Every later message between them ends with a [`Tag`], `HMAC(key, the message)`
//!    truncated to 16 bytes; a receiver drops a message whose tag does not verify, and a
//!    responder drops request numbers it has seen ([`ReplayWindow`]).
//!
//! `base` is the deployment's [`Secret`] when one is set, else the empty key. Without a
//! secret the proofs prove nothing, but the session key still depends on the responder's
//! nonce, which only the initiator receives: a peer that can connect but not read the traffic
//! between two others cannot act in either's name. With a secret, a peer that does not know it
//! can neither open nor join, nor answer as a simulator or a learner.
//!
//! Nonces come from the operating system's generator, not from a run's seeded one: they are
//! secrets, and a run's bits do not depend on them.

use hmac::{Hmac, Mac};
use sha2::Sha256;
use std::path::Path;
use wm_core::{Error, Result};

/// Length of a [`Nonce`].
pub const NONCE_LEN: usize = 16;
/// Length of a [`Tag`] and of a proof.
pub const TAG_LEN: usize = 16;
/// The environment variable that holds a deployment's shared secret when no secret file is
/// configured.
pub const SECRET_ENV: &str = "WMRUN_ZENOH_SECRET";
/// Shortest secret accepted, in bytes.
pub const MIN_SECRET_LEN: usize = 16;

/// A fresh random value of one handshake.
pub type Nonce = [u8; NONCE_LEN];
/// A truncated HMAC-SHA-256.
pub type Tag = [u8; TAG_LEN];

type HmacSha256 = Hmac<Sha256>;

/// A deployment's shared secret. Its `Debug` form does not show it.
#[derive(Clone, PartialEq, Eq, Hash)]
pub struct Secret(Vec<u8>);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Secret({} bytes)", self.0.len())
    }
}

impl Secret {
    /// A secret from its bytes (surrounding whitespace removed); at least
    /// [`MIN_SECRET_LEN`] bytes.
    pub fn new(bytes: &[u8]) -> Result<Secret> {
        let s = bytes.trim_ascii();
        if s.len() < MIN_SECRET_LEN {
            return Err(Error::config(
                "zenoh_secret_file",
                format!(
                    "the shared secret has {} bytes; use at least {MIN_SECRET_LEN} (for instance `openssl rand -hex \
                     32 > secret`)",
                    s.len()
                ),
            ));
        }
        Ok(Secret(s.to_vec()))
    }

    /// The secret in file `path` (its whole content, surrounding whitespace removed).
    pub fn from_file(path: &Path) -> Result<Secret> {
        let bytes = std::fs::read(path).map_err(|e| {
            Error::config(
                "zenoh_secret_file",
                format!("cannot read the shared secret file {}: {e}", path.display()),
            )
        })?;
        Secret::new(&bytes)
    }

    /// The secret of a deployment: the file when one is given, else the [`SECRET_ENV`]
    /// variable when set, else none.
    pub fn resolve(file: Option<&Path>) -> Result<Option<Secret>> {
        match file {
            Some(p) => Secret::from_file(p).map(Some),
            None => match std::env::var_os(SECRET_ENV) {
                Some(v) if !v.is_empty() => Secret::new(v.as_encoded_bytes())
                    .map(Some)
                    .map_err(|e| Error::other(format!("{SECRET_ENV}: {e}"))),
                _ => Ok(None),
            },
        }
    }
}

/// The message a responder (`simulator \`car-0\``, `learner \`wmrun\``) sends when an
/// `initiator`'s (`agent`, `worker`) hello does not verify against its `secret`; `setting`
/// is where the initiator is given the secret.
pub fn refusal(secret: Option<&Secret>, responder: &str, initiator: &str, setting: &str) -> String {
    let why = if secret.is_some() {
        format!("requires a shared secret and the {initiator} did not prove it")
    } else {
        format!("has no shared secret, but the {initiator} used one")
    };
    format!("{responder} {why}: give the {initiator} the deployment's secret ({setting} or {SECRET_ENV})")
}

fn mac(key: &[u8], parts: &[&[u8]]) -> HmacSha256 {
    let mut m = HmacSha256::new_from_slice(key).expect("HMAC takes keys of any length");
    for p in parts {
        // Length-prefixed, so that no two lists of parts hash alike.
        m.update(&(p.len() as u32).to_le_bytes());
        m.update(p);
    }
    m
}

fn truncated(m: HmacSha256) -> Tag {
    let full = m.finalize().into_bytes();
    full[..TAG_LEN].try_into().expect("32 bytes")
}

/// A fresh nonce from the operating system's generator.
pub fn nonce() -> Nonce {
    let mut n = [0u8; NONCE_LEN];
    getrandom::fill(&mut n).expect("the operating system's random generator works");
    n
}

/// What the initiator of a handshake sends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Hello {
    /// The initiator's nonce.
    pub nonce: Nonce,
    /// `HMAC(base, "hello" | label | context | id | nonce)`, truncated.
    pub proof: Tag,
}

/// What the responder answers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Accept {
    /// The responder's nonce.
    pub nonce: Nonce,
    /// `HMAC(base, "accept" | label | context | id | both nonces)`, truncated.
    pub proof: Tag,
}

/// What a handshake is about: the protocol (`label`), the simulator or learner name
/// (`context`) and the initiator's id. Both sides build the same one.
#[derive(Clone, Copy, Debug)]
pub struct Handshake<'a> {
    /// The deployment's secret, if any.
    pub secret: Option<&'a Secret>,
    /// The protocol, for domain separation (`"wmrun-sim-2"`, `"wmrun-learn-3"`).
    pub label: &'a str,
    /// The simulator's or learner's name.
    pub context: &'a str,
    /// The initiator's id (agent or worker).
    pub id: u64,
}

impl Handshake<'_> {
    fn base(&self) -> &[u8] {
        self.secret.map_or(&[][..], |s| &s.0)
    }

    fn parts<'b>(&'b self, what: &'b str, id: &'b [u8; 8], nonces: &[&'b [u8]]) -> Vec<&'b [u8]> {
        let mut p: Vec<&[u8]> = vec![what.as_bytes(), self.label.as_bytes(), self.context.as_bytes(), id];
        p.extend_from_slice(nonces);
        p
    }

    /// The initiator's first message, with a fresh nonce.
    pub fn hello(&self) -> Hello {
        self.hello_with(nonce())
    }

    /// The initiator's first message with a given nonce (tests).
    pub fn hello_with(&self, nonce: Nonce) -> Hello {
        let id = self.id.to_le_bytes();
        Hello {
            nonce,
            proof: truncated(mac(self.base(), &self.parts("hello", &id, &[&nonce]))),
        }
    }

    /// The responder's check of a [`Hello`]: true when its proof was made with this side's
    /// secret (always, when neither side has one).
    pub fn check_hello(&self, hello: &Hello) -> bool {
        let id = self.id.to_le_bytes();
        mac(self.base(), &self.parts("hello", &id, &[&hello.nonce]))
            .verify_truncated_left(&hello.proof)
            .is_ok()
    }

    /// The responder's answer to a checked [`Hello`], and the session key.
    pub fn accept(&self, hello: &Hello) -> (Accept, SessionKey) {
        let n = nonce();
        let id = self.id.to_le_bytes();
        let proof = truncated(mac(self.base(), &self.parts("accept", &id, &[&hello.nonce, &n])));
        (Accept { nonce: n, proof }, self.key(&hello.nonce, &n))
    }

    /// The initiator's check of an [`Accept`] to its [`Hello`]: the session key, or `None`
    /// when the responder does not hold this side's secret (or holds one where this side has
    /// none).
    pub fn finish(&self, hello: &Hello, accept: &Accept) -> Option<SessionKey> {
        let id = self.id.to_le_bytes();
        mac(self.base(), &self.parts("accept", &id, &[&hello.nonce, &accept.nonce]))
            .verify_truncated_left(&accept.proof)
            .ok()?;
        Some(self.key(&hello.nonce, &accept.nonce))
    }

    fn key(&self, a: &Nonce, b: &Nonce) -> SessionKey {
        let id = self.id.to_le_bytes();
        let full = mac(self.base(), &self.parts("session", &id, &[a, b]))
            .finalize()
            .into_bytes();
        SessionKey(full.into())
    }
}

/// The key of one session; every message of the session carries its [`Tag`].
#[derive(Clone, PartialEq, Eq)]
pub struct SessionKey([u8; 32]);

impl std::fmt::Debug for SessionKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SessionKey(..)")
    }
}

impl SessionKey {
    /// The tag of `message`.
    pub fn tag(&self, message: &[u8]) -> Tag {
        truncated(mac(&self.0, &[message]))
    }

    /// True when `tag` is `message`'s (compared in constant time).
    pub fn verify(&self, message: &[u8], tag: &[u8]) -> bool {
        tag.len() == TAG_LEN && mac(&self.0, &[message]).verify_truncated_left(tag).is_ok()
    }

    /// Appends `message`'s tag to it.
    pub fn seal(&self, message: &mut Vec<u8>) {
        let t = self.tag(message);
        message.extend_from_slice(&t);
    }

    /// Checks the tag at the end of `sealed`; the message without it when it verifies.
    pub fn open<'a>(&self, sealed: &'a [u8]) -> Option<&'a [u8]> {
        let cut = sealed.len().checked_sub(TAG_LEN)?;
        let (m, t) = sealed.split_at(cut);
        self.verify(m, t).then_some(m)
    }
}

/// Request numbers a responder has accepted in one session: a number is accepted once, and
/// only if it is above the highest seen or one of the [`ReplayWindow::WIDTH`] below it not
/// seen yet (requests of one session from several threads may arrive a little out of order).
#[derive(Clone, Debug, Default)]
pub struct ReplayWindow {
    highest: u64,
    /// Bit `i` set: `highest - i` was seen.
    seen: u128,
}

impl ReplayWindow {
    /// How far below the highest number a late request may be.
    pub const WIDTH: u64 = 128;

    /// Records `seq`; false when it was seen before or is too old.
    pub fn accept(&mut self, seq: u64) -> bool {
        if seq > self.highest {
            let shift = seq - self.highest;
            self.seen = if shift >= 128 { 0 } else { self.seen << shift };
            self.seen |= 1;
            self.highest = seq;
            return true;
        }
        let back = self.highest - seq;
        if back >= Self::WIDTH {
            return false;
        }
        let bit = 1u128 << back;
        if self.seen & bit != 0 {
            return false;
        }
        self.seen |= bit;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hs<'a>(secret: Option<&'a Secret>) -> Handshake<'a> {
        Handshake {
            secret,
            label: "test-1",
            context: "car-0",
            id: 42,
        }
    }

    #[test]
    fn both_sides_derive_one_key_and_tags_verify() {
        let s = Secret::new(b"0123456789abcdef0123").unwrap();
        for secret in [None, Some(&s)] {
            let h = hs(secret).hello();
            assert!(hs(secret).check_hello(&h));
            let (a, k1) = hs(secret).accept(&h);
            let k2 = hs(secret).finish(&h, &a).expect("the accept verifies");
            assert_eq!(k1, k2);
            let mut m = b"a step".to_vec();
            k1.seal(&mut m);
            assert_eq!(k2.open(&m), Some(&b"a step"[..]));
            m[0] ^= 1;
            assert_eq!(k2.open(&m), None, "a changed message fails");
            assert_eq!(k2.open(b"short"), None);
        }
    }

    #[test]
    fn a_peer_without_the_secret_is_refused_both_ways() {
        let s = Secret::new(b"0123456789abcdef0123").unwrap();
        let other = Secret::new(b"another secret, long enough").unwrap();
        let h = hs(None).hello();
        assert!(
            !hs(Some(&s)).check_hello(&h),
            "no secret: refused by a responder with one"
        );
        let h = hs(Some(&other)).hello();
        assert!(!hs(Some(&s)).check_hello(&h), "another secret: refused");
        // A responder without the initiator's secret cannot make an accept it takes.
        let h = hs(Some(&s)).hello();
        let (a, _) = hs(None).accept(&h);
        assert!(hs(Some(&s)).finish(&h, &a).is_none());
        // The context and id are bound in.
        let h = hs(Some(&s)).hello();
        let mut elsewhere = hs(Some(&s));
        elsewhere.context = "car-1";
        assert!(!elsewhere.check_hello(&h));
        let mut other_id = hs(Some(&s));
        other_id.id = 43;
        assert!(!other_id.check_hello(&h));
    }

    #[test]
    fn keys_differ_per_session() {
        let h = hs(None).hello();
        let (_, k1) = hs(None).accept(&h);
        let (_, k2) = hs(None).accept(&h);
        assert_ne!(k1, k2, "the responder's nonce makes each session's key its own");
    }

    #[test]
    fn replay_window_takes_each_number_once() {
        let mut w = ReplayWindow::default();
        assert!(w.accept(5));
        assert!(!w.accept(5));
        assert!(w.accept(3), "a little late, first time");
        assert!(!w.accept(3));
        assert!(w.accept(200));
        assert!(!w.accept(5), "too old");
        assert!(w.accept(199));
        assert!(w.accept(1000));
        assert!(!w.accept(1000 - ReplayWindow::WIDTH));
        assert!(w.accept(1000 - ReplayWindow::WIDTH + 1));
    }

    #[test]
    fn short_secrets_are_refused_and_never_printed() {
        assert!(Secret::new(b"short").is_err());
        let s = Secret::new(b"  0123456789abcdef\n").unwrap();
        assert_eq!(format!("{s:?}"), "Secret(16 bytes)");
    }
}
