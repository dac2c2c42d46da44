//! Quotas: what one client may hold (docs/protocol.md §9, "Quotas").
//!
//! A client is the identity a connection proved when it has one (its CURVE public key, or the
//! user libzmq's authentication reports for it), else the connection itself. Its handles and
//! envs, over all its connections, count against `max_handles_per_client` and
//! `max_envs_per_client`. Beside them, a **reserve**: a `make` that takes a client beyond its
//! first `reserved_envs` envs must leave `reserved_envs` envs free, so that however many
//! connections took envs before, a newcomer can make a handle of `reserved_envs` envs (unless
//! clients each holding no more than that took the reserve itself: without authentication,
//! one host can open many connections).

use super::sched::ClientKey;
use junction_protocol::Limits;
use std::collections::HashMap;

/// What one client holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Holding {
    pub(crate) envs: u64,
    pub(crate) handles: u32,
}

/// The client a request counts against: `user` when the connection proved one, else the
/// connection (`peer`, its routing id).
pub(crate) fn client_of(peer: &[u8], user: Option<&str>) -> ClientKey {
    let mut key = Vec::with_capacity(5 + user.map_or(peer.len(), str::len));
    match user {
        Some(u) => {
            key.extend_from_slice(b"user:");
            key.extend_from_slice(u.as_bytes());
        }
        None => {
            key.extend_from_slice(b"conn:");
            key.extend_from_slice(peer);
        }
    }
    key.into()
}

/// Whether a client holding `held` may make a handle of `n` more envs while `total` envs exist.
pub(crate) fn check(limits: &Limits, held: Holding, total: u64, n: u32) -> Result<(), String> {
    let n = n as u64;
    if held.handles >= limits.max_handles_per_client {
        return Err(format!(
            "this client has {} handles, the limit is {} (max_handles_per_client)",
            held.handles, limits.max_handles_per_client
        ));
    }
    if held.envs + n > limits.max_envs_per_client as u64 {
        return Err(format!(
            "this client has {} envs; {n} more exceed max_envs_per_client {}",
            held.envs, limits.max_envs_per_client
        ));
    }
    let max = limits.max_envs_total as u64;
    if total + n > max {
        return Err(format!("{total} envs exist; {n} more exceed max_envs_total {max}"));
    }
    let reserve = (limits.reserved_envs as u64).min(max);
    if held.envs + n > reserve && total + n + reserve > max {
        return Err(format!(
            "{total} envs exist; {n} more would leave fewer than reserved_envs {reserve} of \
             max_envs_total {max} free for other clients (a client's first {reserve} envs may use \
             them)"
        ));
    }
    Ok(())
}

/// Counts a new handle of `envs` envs against `client`.
pub(crate) fn take(holding: &mut HashMap<ClientKey, Holding>, client: &ClientKey, envs: u64) {
    let h = holding.entry(client.clone()).or_default();
    h.envs += envs;
    h.handles += 1;
}

/// Gives a freed handle of `envs` envs back.
pub(crate) fn give_back(holding: &mut HashMap<ClientKey, Holding>, client: &ClientKey, envs: u64) {
    if let Some(h) = holding.get_mut(client) {
        h.envs = h.envs.saturating_sub(envs);
        h.handles = h.handles.saturating_sub(1);
        if h.handles == 0 {
            holding.remove(client);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(total: u32, reserved: u32) -> Limits {
        Limits { max_envs_total: total, reserved_envs: reserved, ..Limits::default() }
    }

    #[test]
    fn the_reserve_is_left_for_a_clients_first_envs() {
        let l = limits(1000, 64);
        let none = Holding::default();
        let some = Holding { envs: 10, handles: 1 };
        let many = Holding { envs: 100, handles: 1 };
        // Bulk takers stop 64 short of the total.
        assert!(check(&l, none, 0, 936).is_ok());
        assert!(check(&l, none, 0, 937).is_err());
        assert!(check(&l, many, 936, 1).is_err());
        // A newcomer still gets 64; a client's first 64 may use the reserve.
        assert!(check(&l, none, 936, 64).is_ok());
        assert!(check(&l, none, 936, 65).is_err());
        assert!(check(&l, some, 936, 54).is_ok(), "10 held + 54: its first 64");
        assert!(check(&l, some, 936, 55).is_err());
        assert!(check(&l, some, 800, 136).is_ok());
    }

    #[test]
    fn identities_and_connections_are_distinct_clients() {
        assert_eq!(client_of(b"a", Some("K")), client_of(b"b", Some("K")));
        assert_ne!(client_of(b"a", None), client_of(b"b", None));
        assert_ne!(client_of(b"K", None), client_of(b"x", Some("K")));
    }
}
