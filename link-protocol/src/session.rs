//! Sessions: the keys of each direction, and the handshake that opens a session
//! (`docs/protocol.md`, sections 4 and 13).
//!
//! ```text
//! policy                                              controller
//!   Hello { nonce: Np, echo: 0 }   ── hello key p2c ──►  Responder::answer: offer (Np, Nc)
//!   Initiator::on_hello            ◄── hello key c2p ──  Hello { nonce: Nc, echo: Np }
//!   session keys from (Np, Nc)
//!   any message                    ── data key p2c ──►  the offer is taken up: session open
//! ```
//!
//! Every key comes from the pre-shared link key by HKDF-SHA256, with the direction in its
//! label, so a datagram never verifies on the side that sent it. Data keys also take both
//! nonces as salt: a datagram of any other session, before or after a restart of either
//! side, fails the MAC. The controller's nonce must come from a real random number
//! generator; the policy's must not repeat.

use seam_hal::{Duration, Instant};

use crate::mac::Key;

/// Bytes of a handshake nonce.
pub const NONCE_LEN: usize = 16;
/// A handshake nonce.
pub type Nonce = [u8; NONCE_LEN];
/// The nonce of a controller Hello that offers no session (the policy's Hello was refused).
pub const NO_SESSION: Nonce = [0; NONCE_LEN];
/// Offers a [`Responder`] keeps open at once.
pub const CANDIDATES: usize = 4;
/// Shortest interval between two new offers: a flood of replayed Hellos cannot evict an
/// offer younger than `CANDIDATES ×` this (100 ms).
pub const OFFER_INTERVAL: Duration = Duration::from_millis(25);

/// Which end of the link.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    /// The controller (the time master, the handshake's responder).
    Controller,
    /// The policy server (the handshake's initiator).
    Policy,
}

impl Role {
    /// The other end.
    #[must_use]
    pub const fn peer(self) -> Role {
        match self {
            Role::Controller => Role::Policy,
            Role::Policy => Role::Controller,
        }
    }

    /// The direction of the datagrams this end sends, as it appears in key labels.
    const fn direction(self) -> &'static str {
        match self {
            Role::Controller => "c2p",
            Role::Policy => "p2c",
        }
    }
}

/// Writes `prefix ‖ direction` into `buf` and returns it.
fn label<'a>(buf: &'a mut [u8; 32], prefix: &str, from: Role) -> &'a [u8] {
    let mut n = 0;
    for b in prefix.bytes().chain(from.direction().bytes()) {
        if let Some(slot) = buf.get_mut(n) {
            *slot = b;
            n += 1;
        }
    }
    buf.get(..n).unwrap_or(&[])
}

/// The key of the Hellos `from` sends: HKDF-SHA256 of the link key, empty salt, info
/// `"seam v3 hello c2p"` or `"seam v3 hello p2c"`.
#[must_use]
pub fn hello_key(link: &Key, from: Role) -> Key {
    let mut buf = [0u8; 32];
    link.derive(&[], label(&mut buf, "seam v3 hello ", from))
}

/// The key of every other datagram `from` sends in the session of the two nonces:
/// HKDF-SHA256 of the link key, salt `policy_nonce ‖ controller_nonce`, info
/// `"seam v3 data c2p"` or `"seam v3 data p2c"`.
#[must_use]
pub fn session_key(link: &Key, from: Role, policy_nonce: &Nonce, controller_nonce: &Nonce) -> Key {
    let mut salt = [0u8; 2 * NONCE_LEN];
    let (p, c) = salt.split_at_mut(NONCE_LEN);
    p.copy_from_slice(policy_nonce);
    c.copy_from_slice(controller_nonce);
    let mut buf = [0u8; 32];
    link.derive(&salt, label(&mut buf, "seam v3 data ", from))
}

/// The two keys of one end in one session.
#[derive(Clone, Debug)]
pub struct SessionKeys {
    /// The key of the datagrams this end sends.
    pub tx: Key,
    /// The key of the datagrams it receives.
    pub rx: Key,
}

impl SessionKeys {
    /// The keys of `me` in the session of the two nonces.
    #[must_use]
    pub fn derive(link: &Key, me: Role, policy_nonce: &Nonce, controller_nonce: &Nonce) -> Self {
        SessionKeys {
            tx: session_key(link, me, policy_nonce, controller_nonce),
            rx: session_key(link, me.peer(), policy_nonce, controller_nonce),
        }
    }
}

/// What the controller answers an acceptable policy Hello with.
#[derive(Clone, Debug)]
pub enum Answer {
    /// The Hello of the session already open: its nonce again (a duplicate or a replay;
    /// nothing changes).
    Open(Nonce),
    /// A Hello already offered a session: the same nonce again.
    Repeat(Nonce),
    /// A new offer, in `slot`: answer with `nonce`; the receiver tries `rx` on datagrams
    /// the open session's key does not verify, and the first that verifies opens it.
    New {
        /// The offer's slot.
        slot: usize,
        /// The controller's nonce.
        nonce: Nonce,
        /// The key of the policy's datagrams in the offered session.
        rx: Key,
    },
    /// Less than [`OFFER_INTERVAL`] after the last new offer: not answered.
    Suppressed,
}

/// The controller's half of the handshake: offers sessions to policy Hellos, opens the
/// one the policy takes up.
#[derive(Clone, Debug)]
pub struct Responder {
    link: Key,
    offers: [Option<(Nonce, Nonce)>; CANDIDATES],
    next: usize,
    last_offer: Option<Instant>,
    open: Option<(Nonce, Nonce)>,
}

impl Responder {
    /// A responder for the link key `link`, with no session open.
    #[must_use]
    pub fn new(link: Key) -> Self {
        Responder {
            link,
            offers: [None; CANDIDATES],
            next: 0,
            last_offer: None,
            open: None,
        }
    }

    /// The nonces (policy, controller) of the open session.
    #[must_use]
    pub const fn open_session(&self) -> Option<(Nonce, Nonce)> {
        self.open
    }

    /// The answer to a policy Hello with `policy_nonce` at `now`; `fresh` draws a new
    /// controller nonce (from a random number generator) when a new offer is made.
    pub fn answer(
        &mut self,
        now: Instant,
        policy_nonce: &Nonce,
        fresh: &mut dyn FnMut() -> Nonce,
    ) -> Answer {
        if let Some((p, c)) = self.open {
            if p == *policy_nonce {
                return Answer::Open(c);
            }
        }
        if let Some((_, c)) = self
            .offers
            .iter()
            .flatten()
            .find(|(p, _)| p == policy_nonce)
        {
            return Answer::Repeat(*c);
        }
        if self
            .last_offer
            .is_some_and(|t| now.signed_since(t) < OFFER_INTERVAL)
        {
            return Answer::Suppressed;
        }
        let mut nonce = fresh();
        if nonce == NO_SESSION {
            nonce = fresh();
        }
        let slot = self.next;
        self.next = (self.next + 1) % CANDIDATES;
        if let Some(o) = self.offers.get_mut(slot) {
            *o = Some((*policy_nonce, nonce));
        }
        self.last_offer = Some(now);
        Answer::New {
            slot,
            nonce,
            rx: session_key(&self.link, Role::Policy, policy_nonce, &nonce),
        }
    }

    /// The offer in `slot` was taken up (a datagram verified under its key): it is the
    /// session from now on, every other offer is withdrawn. Returns the controller's keys.
    pub fn take_up(&mut self, slot: usize) -> Option<SessionKeys> {
        let (p, c) = self.offers.get(slot).copied().flatten()?;
        self.offers = [None; CANDIDATES];
        self.open = Some((p, c));
        Some(SessionKeys::derive(&self.link, Role::Controller, &p, &c))
    }
}

/// Why a controller Hello opened no session.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum HandshakeError {
    /// It echoes another nonce than this attempt's: an old Hello, replayed or late.
    #[error("controller Hello answering another handshake")]
    Unsolicited,
    /// It offers no session ([`NO_SESSION`]): the controller refused the policy's Hello.
    #[error("the controller refused the Hello")]
    Refused,
}

/// The policy's half of the handshake: one attempt at a time, under its own nonce.
#[derive(Clone, Debug)]
pub struct Initiator {
    link: Key,
    nonce: Nonce,
    open: Option<Nonce>,
}

impl Initiator {
    /// An attempt under `nonce` (random, never repeated) for the link key `link`.
    #[must_use]
    pub fn new(link: Key, nonce: Nonce) -> Self {
        Initiator {
            link,
            nonce,
            open: None,
        }
    }

    /// This attempt's nonce: the `nonce` of the policy's Hello.
    #[must_use]
    pub const fn nonce(&self) -> Nonce {
        self.nonce
    }

    /// `true` once a controller Hello opened the session.
    #[must_use]
    pub const fn is_open(&self) -> bool {
        self.open.is_some()
    }

    /// Starts a new attempt under `nonce`; the session, if one was open, is closed.
    pub fn restart(&mut self, nonce: Nonce) {
        self.nonce = nonce;
        self.open = None;
    }

    /// A controller Hello echoing `echo` and offering `controller_nonce`. `Ok(Some)`: the
    /// keys of a session opened now; `Ok(None)`: the session already open under that
    /// nonce (a duplicate).
    ///
    /// # Errors
    /// [`HandshakeError`] if the Hello answers another attempt or offers no session.
    pub fn on_hello(
        &mut self,
        echo: &Nonce,
        controller_nonce: &Nonce,
    ) -> Result<Option<SessionKeys>, HandshakeError> {
        if *echo != self.nonce {
            return Err(HandshakeError::Unsolicited);
        }
        if *controller_nonce == NO_SESSION {
            return Err(HandshakeError::Refused);
        }
        if self.open == Some(*controller_nonce) {
            return Ok(None);
        }
        self.open = Some(*controller_nonce);
        Ok(Some(SessionKeys::derive(
            &self.link,
            Role::Policy,
            &self.nonce,
            controller_nonce,
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn link() -> Key {
        Key::new(core::array::from_fn(|i| i as u8))
    }

    #[test]
    fn every_key_differs_by_direction_and_session() {
        let k = link();
        let (a, b) = ([1u8; 16], [2u8; 16]);
        let tags = [
            hello_key(&k, Role::Controller).tag(b"x"),
            hello_key(&k, Role::Policy).tag(b"x"),
            session_key(&k, Role::Controller, &a, &b).tag(b"x"),
            session_key(&k, Role::Policy, &a, &b).tag(b"x"),
            session_key(&k, Role::Policy, &a, &a).tag(b"x"),
            session_key(&k, Role::Policy, &b, &a).tag(b"x"),
        ];
        for (i, x) in tags.iter().enumerate() {
            for y in tags.get(i + 1..).unwrap_or(&[]) {
                assert_ne!(x, y);
            }
        }
    }

    #[test]
    fn both_ends_derive_matching_keys() {
        let mut responder = Responder::new(link());
        let mut initiator = Initiator::new(link(), [7; 16]);
        let Answer::New { slot, nonce, rx } =
            responder.answer(Instant::from_micros(0), &initiator.nonce(), &mut || [9; 16])
        else {
            panic!("no offer");
        };
        let policy = initiator.on_hello(&[7; 16], &nonce).unwrap().unwrap();
        assert_eq!(policy.tx.tag(b"m"), rx.tag(b"m"));
        let controller = responder.take_up(slot).unwrap();
        assert_eq!(controller.tx.tag(b"m"), policy.rx.tag(b"m"));
        assert_eq!(controller.rx.tag(b"m"), policy.tx.tag(b"m"));
        // The same Hello again: the open session's nonce, no new offer.
        assert!(matches!(
            responder.answer(Instant::from_micros(1), &[7; 16], &mut || [3; 16]),
            Answer::Open(n) if n == [9; 16]
        ));
        assert_eq!(
            initiator.on_hello(&[7; 16], &nonce).unwrap().map(|_| ()),
            None
        );
    }

    #[test]
    fn offers_repeat_are_rate_limited_and_rotate() {
        let mut r = Responder::new(link());
        let mut n = 10u8;
        let mut fresh = || {
            n += 1;
            [n; 16]
        };
        let t = |ms| Instant::from_micros(ms * 1000);
        assert!(matches!(
            r.answer(t(0), &[1; 16], &mut fresh),
            Answer::New { slot: 0, .. }
        ));
        assert!(matches!(r.answer(t(1), &[1; 16], &mut fresh), Answer::Repeat(x) if x == [11; 16]));
        assert!(matches!(
            r.answer(t(10), &[2; 16], &mut fresh),
            Answer::Suppressed
        ));
        for (i, ms) in [(1usize, 25u64), (2, 50), (3, 75), (0, 100)] {
            let p = [i as u8 + 2; 16];
            assert!(
                matches!(r.answer(t(ms), &p, &mut fresh), Answer::New { slot, .. } if slot == i)
            );
        }
        // The first offer was evicted by the fifth.
        assert!(r.take_up(0).is_some());
        assert!(r.take_up(1).is_none(), "taking one up withdraws the others");
    }

    #[test]
    fn initiator_refuses_other_attempts_and_refusals() {
        let mut i = Initiator::new(link(), [5; 16]);
        assert_eq!(
            i.on_hello(&[6; 16], &[1; 16]).err(),
            Some(HandshakeError::Unsolicited)
        );
        assert_eq!(
            i.on_hello(&[5; 16], &NO_SESSION).err(),
            Some(HandshakeError::Refused)
        );
        assert!(!i.is_open());
        assert!(i.on_hello(&[5; 16], &[1; 16]).unwrap().is_some());
        i.restart([8; 16]);
        assert!(!i.is_open());
        assert_eq!(
            i.on_hello(&[5; 16], &[1; 16]).err(),
            Some(HandshakeError::Unsolicited)
        );
    }
}
