//! Token authentication with a brake: the token check, the per-address failure count that
//! grows the delay before each wrong answer, and the pre-authentication line parser that reads
//! nothing but an `auth` request.
//!
//! - The comparison takes the same time whatever the guess shares with the token, its length
//!   included: both are hashed with SipHash under a key drawn at start (a keyed PRF, so timing
//!   of the 8-byte comparison tells nothing about the token), and only equal hashes are then
//!   compared byte for byte (which a wrong guess reaches with probability 2⁻⁶⁴).
//! - Each wrong token from an address doubles the delay before the next wrong answer to that
//!   address ([`BASE_DELAY`], at most [`MAX_DELAY`]); an address with no failure for
//!   [`FORGET_AFTER`] starts again. A success clears its count. The table is bounded
//!   ([`MAX_ADDRESSES`]; the stalest entry goes first).
//! - The session closes a connection after `server.max_auth_failures` wrong tokens and logs
//!   every failure with its address (stderr / the journal).

use pas_protocol::RequestId;
use serde::Deserialize;
use std::collections::HashMap;
use std::hash::{BuildHasher, RandomState};
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Delay before the answer to an address's first wrong token.
pub const BASE_DELAY: Duration = Duration::from_millis(50);
/// Longest delay before a wrong answer.
pub const MAX_DELAY: Duration = Duration::from_secs(5);
/// An address without a failure for this long starts from [`BASE_DELAY`] again.
pub const FORGET_AFTER: Duration = Duration::from_secs(600);
/// Addresses remembered at most.
pub const MAX_ADDRESSES: usize = 4096;

struct Failures {
    count: u32,
    last: Instant,
}

/// The token and the failure table.
pub struct Auth {
    key: RandomState,
    token: String,
    token_hash: u64,
    failures: Mutex<HashMap<IpAddr, Failures>>,
}

impl Auth {
    /// A checker for `token`.
    pub fn new(token: String) -> Auth {
        let key = RandomState::new();
        let token_hash = key.hash_one(token.as_bytes());
        Auth {
            key,
            token,
            token_hash,
            failures: Mutex::new(HashMap::new()),
        }
    }

    /// Whether `guess` is the token, in time independent of how much of it is right.
    pub fn check(&self, guess: &str) -> bool {
        self.key.hash_one(guess.as_bytes()) == self.token_hash && guess == self.token
    }

    /// Counts a wrong token from `ip`; returns the address's failure count and the delay to
    /// wait before answering.
    pub fn failed(&self, ip: IpAddr) -> (u32, Duration) {
        let now = Instant::now();
        let mut t = self.failures.lock().unwrap_or_else(|e| e.into_inner());
        if t.len() >= MAX_ADDRESSES && !t.contains_key(&ip) {
            t.retain(|_, f| now.duration_since(f.last) < FORGET_AFTER);
            if t.len() >= MAX_ADDRESSES {
                if let Some(stalest) = t.iter().min_by_key(|(_, f)| f.last).map(|(a, _)| *a) {
                    t.remove(&stalest);
                }
            }
        }
        let f = t.entry(ip).or_insert(Failures {
            count: 0,
            last: now,
        });
        if now.duration_since(f.last) >= FORGET_AFTER {
            f.count = 0;
        }
        f.count = f.count.saturating_add(1);
        f.last = now;
        (f.count, delay_for(f.count))
    }

    /// A correct token from `ip`: its count starts again.
    pub fn succeeded(&self, ip: IpAddr) {
        self.failures
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&ip);
    }
}

/// The delay before answering the `n`-th (1-based) wrong token of an address.
pub fn delay_for(n: u32) -> Duration {
    let doublings = n.saturating_sub(1).min(16);
    (BASE_DELAY * (1u32 << doublings)).min(MAX_DELAY)
}

/// The only request read before authentication.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AuthLine {
    id: RequestId,
    cmd: String,
    token: String,
}

/// Reads `line` as an `auth` request: `(id, token)`, or `None` for anything else (which is
/// not looked at further).
pub fn parse_auth_line(line: &[u8]) -> Option<(RequestId, String)> {
    let a: AuthLine = serde_json::from_slice(line).ok()?;
    (a.cmd == "auth").then_some((a.id, a.token))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_token_passes() {
        let a = Auth::new("s3cret".into());
        assert!(a.check("s3cret"));
        for wrong in [
            "",
            "s",
            "s3cre",
            "s3cret ",
            "s3creT",
            "s3cret-and-more",
            "x",
        ] {
            assert!(!a.check(wrong), "{wrong:?}");
        }
    }

    #[test]
    fn the_delay_doubles_per_failure_and_is_capped() {
        assert_eq!(delay_for(1), BASE_DELAY);
        assert_eq!(delay_for(2), BASE_DELAY * 2);
        assert_eq!(delay_for(3), BASE_DELAY * 4);
        assert_eq!(delay_for(40), MAX_DELAY);
        let a = Auth::new("t".into());
        let ip: IpAddr = "10.0.0.1".parse().unwrap();
        let other: IpAddr = "10.0.0.2".parse().unwrap();
        assert_eq!(a.failed(ip), (1, BASE_DELAY));
        assert_eq!(a.failed(ip), (2, BASE_DELAY * 2));
        assert_eq!(a.failed(other), (1, BASE_DELAY), "per address");
        a.succeeded(ip);
        assert_eq!(a.failed(ip), (1, BASE_DELAY), "a success starts again");
    }

    #[test]
    fn the_table_is_bounded() {
        let a = Auth::new("t".into());
        for i in 0..(MAX_ADDRESSES as u32 + 10) {
            a.failed(IpAddr::from(i.to_be_bytes()));
        }
        assert!(a.failures.lock().unwrap().len() <= MAX_ADDRESSES);
    }

    #[test]
    fn nothing_but_auth_is_read_before_auth() {
        assert_eq!(
            parse_auth_line(br#"{"id":3,"cmd":"auth","token":"x"}"#),
            Some((3, "x".into()))
        );
        for other in [
            &br#"{"id":3,"cmd":"status"}"#[..],
            br#"{"id":3,"cmd":"auth"}"#,
            br#"{"id":3,"cmd":"auth","token":"x","extra":1}"#,
            br#"{"id":3,"cmd":"move","token":"x"}"#,
            b"not json",
        ] {
            assert_eq!(parse_auth_line(other), None);
        }
    }
}
