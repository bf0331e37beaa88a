//! A liveliness token that another process holds (the coordinator's, the bridge's), as
//! a process that depends on that process watches it. A token that went is not yet the
//! process gone: a link that flapped (a lease that ran out while a router or a host was
//! starved) loses the tokens behind it until the session reconnects and Zenoh declares
//! them again, and a router can drop tokens and not declare them again (the fleet's
//! faults test saw `ERROR Unknown token` and every token gone at once as a packet-loss
//! fault ended, while every process still ran). So a vanished token is weighed against
//! evidence before it ends anything:
//!
//! - a message of the process's own (the bridge's report, its perception) says it
//!   lives, whatever its token did ([`Vanish::heard`]); it is looked into (every
//!   250 ms) only once it is silent;
//! - every endpoint this process joined through refusing connections says the process
//!   behind them is gone (the coordinator an 8-CAV mesh hangs off): gone at once;
//! - after [`GONE_GRACE`], the network is asked (a liveliness query): a token that is
//!   there again was a flap;
//! - while this process is connected to the others, a token that stays away, with no
//!   message of its own, for [`flap_grace`] (two leases and a second: long enough for
//!   the other side to see its own link dead and reconnect) means its process is gone;
//! - while this process is connected to nobody, it is the one cut off: its session
//!   reconnects and the token comes back, or [`ORPHAN_GRACE`] runs out.
//!
//! Every agent watches the coordinator's and the bridge's token this way, the bridge and
//! the memory service the coordinator's, and the coordinator the bridge's (the memory
//! service has no message of the coordinator's to go by: the token's rules alone).

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tracing::info;
use zenoh::{Session, Wait};

/// How long a vanished token is waited for before the network is asked about it.
pub const GONE_GRACE: Duration = Duration::from_millis(500);
/// How long it is waited for while this process is connected to nobody (it is the one
/// that was stopped or cut off).
pub const ORPHAN_GRACE: Duration = Duration::from_secs(30);

/// How long a token may stay away, with no message of its process's own, while this
/// process is connected to the others, for sessions with a link lease of `lease_ms`
/// (`None`: [`crate::bus::LEASE_MS`]): two leases and a second.
pub fn flap_grace(lease_ms: Option<u64>) -> Duration {
    Duration::from_millis(2 * lease_ms.unwrap_or(crate::bus::LEASE_MS) + 1000)
}

/// One watched token: what it is (for the logs), its key, and since when it is gone.
#[derive(Debug)]
pub struct Vanish {
    what: &'static str,
    key: String,
    /// [`flap_grace`] of this process's sessions.
    flap_grace: Duration,
    lost: Option<Lost>,
}

/// A token that went.
#[derive(Debug, Clone, Copy)]
struct Lost {
    /// When it went.
    since: Instant,
    /// The last message of its process's own since (or `since`).
    heard: Instant,
    /// Whether this process was connected to anybody at every look since.
    connected: bool,
    /// Not asked of the network again before this.
    next_look: Instant,
}

impl Lost {
    fn new(since: Instant, connected: bool) -> Self {
        Self {
            since,
            heard: since,
            connected,
            next_look: since,
        }
    }
}

/// How often a token still missing is asked about (a query and connection attempts).
const LOOK_EVERY: Duration = Duration::from_millis(250);

impl Vanish {
    pub fn new(what: &'static str, key: String, flap_grace: Duration) -> Self {
        Self {
            what,
            key,
            flap_grace,
            lost: None,
        }
    }

    /// The token came (`alive`) or went, as the liveliness subscriber said; logged.
    pub fn event(&mut self, session: &Session, alive: bool) {
        let connected = connected(session);
        info!(what = self.what, alive, connected, "liveliness token");
        self.lost = (!alive).then(|| Lost::new(Instant::now(), connected));
    }

    /// Whether the token is gone and not yet judged (a caller polls [`Vanish::gone`]
    /// while this holds).
    pub fn is_lost(&self) -> bool {
        self.lost.is_some()
    }

    /// Evidence that the process lives (a message of its own arrived): whatever its
    /// token did, it is not gone yet. The token stays missing, so the wait goes on from
    /// now (a process that falls silent later is judged then).
    pub fn heard(&mut self) {
        if let Some(lost) = self.lost.as_mut() {
            if lost.heard == lost.since {
                info!(what = self.what, "its token is gone but it is heard");
            }
            lost.heard = Instant::now();
        }
    }

    /// Whether the token's process is gone for good (see the module's rules). Cheap
    /// while nothing is lost or its process is heard; else, at most every 250 ms, a
    /// connection attempt to each joined endpoint and a liveliness query (at most
    /// 300 ms).
    pub fn gone(&mut self, session: &Session, joined_through: &[SocketAddr]) -> bool {
        let Some(lost) = self.lost.as_mut() else {
            return false;
        };
        let connected_now = connected(session);
        // One look at being cut off since the token went makes this process the one
        // that was cut off (the token's delete can arrive a moment before the session
        // drops the dead link, so "connected" at the delete alone does not tell).
        lost.connected &= connected_now;
        // Not looked into while its process is heard (it lives), nor more often than
        // every LOOK_EVERY: a look costs a connection attempt and a query.
        let now = Instant::now();
        if now < lost.heard + LOOK_EVERY || now < lost.next_look {
            return false;
        }
        lost.next_look = now + LOOK_EVERY;
        let lost = *lost;
        let refused = endpoints_refuse(joined_through);
        if !refused && now < lost.since + GONE_GRACE {
            return false;
        }
        if !refused && token_alive(session, &self.key) {
            info!(what = self.what, "token back: a link flapped");
            self.lost = None;
            return false;
        }
        // Silent for: since the token went or since its process was last heard.
        let quiet = lost.heard.elapsed();
        let gone = refused
            || (connected_now && lost.connected && quiet >= self.flap_grace)
            || quiet >= ORPHAN_GRACE;
        if gone {
            info!(
                what = self.what,
                connected_now,
                connected_throughout = lost.connected,
                gone_s = lost.since.elapsed().as_secs_f64(),
                quiet_s = quiet.as_secs_f64(),
                "token gone for good"
            );
        }
        gone
    }
}

/// Whether a liveliness token on `key` exists now, asked of the network (a liveliness
/// query, bounded by 300 ms).
pub fn token_alive(session: &Session, key: &str) -> bool {
    session
        .liveliness()
        .get(key)
        .timeout(Duration::from_millis(300))
        .wait()
        .map(|replies| replies.recv().is_ok_and(|r| r.result().is_ok()))
        .unwrap_or(false)
}

/// Whether this process has a live transport to any other Zenoh node: without one it
/// is the one cut off (stopped, disconnected), not the others gone.
pub fn connected(session: &Session) -> bool {
    let info = session.info();
    let peers = info.peers_zid().wait().next().is_some();
    peers || info.routers_zid().wait().next().is_some()
}

/// The addresses of `tcp/ADDR:PORT` and `tls/ADDR:PORT` endpoints among `connect`
/// (addresses, not host names): where a process joined the bus, for
/// [`endpoints_refuse`].
pub fn joined_through(connect: &[String]) -> Vec<SocketAddr> {
    connect
        .iter()
        .filter_map(|e| {
            e.strip_prefix("tcp/")
                .or_else(|| e.strip_prefix("tls/"))?
                .parse()
                .ok()
        })
        .collect()
}

/// Whether every one of `endpoints` (at least one) refuses a TCP connection now.
pub fn endpoints_refuse(endpoints: &[SocketAddr]) -> bool {
    !endpoints.is_empty()
        && endpoints.iter().all(|a| {
            std::net::TcpStream::connect_timeout(a, Duration::from_millis(300))
                .is_err_and(|e| e.kind() == std::io::ErrorKind::ConnectionRefused)
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A peer session on loopback: listening on `listen`, or connecting to `connect`.
    fn session(listen: Option<u16>, connect: Option<u16>) -> Session {
        let mut config = zenoh::Config::default();
        let endpoints = |p: Option<u16>| match p {
            Some(p) => format!("[\"tcp/127.0.0.1:{p}\"]"),
            None => "[]".to_owned(),
        };
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        config
            .insert_json5("listen/endpoints", &endpoints(listen))
            .unwrap();
        config
            .insert_json5("connect/endpoints", &endpoints(connect))
            .unwrap();
        zenoh::open(config).wait().unwrap()
    }

    fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(10);
        while !f() {
            assert!(Instant::now() < deadline, "{what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    #[test]
    fn a_token_that_is_there_after_the_grace_is_a_flap_and_one_still_gone_is_gone() {
        let port = crate::bus::free_port().unwrap();
        let holder = session(Some(port), None);
        let watcher = session(None, Some(port));
        wait_until("the watcher connects", || connected(&watcher));
        let key = "convoy/test/vanish/alive".to_owned();
        let token = holder
            .liveliness()
            .declare_token(key.clone())
            .wait()
            .unwrap();
        wait_until("the token is seen", || token_alive(&watcher, &key));
        let grace = flap_grace(Some(200));
        assert_eq!(grace, Duration::from_millis(1400));
        let mut v = Vanish::new("test", key.clone(), grace);
        assert!(!v.gone(&watcher, &[]), "nothing lost");
        // A delete that a flap delivered: within the grace it is waited for; after it
        // the network is asked, and the token is there.
        v.event(&watcher, false);
        assert!(v.is_lost());
        assert!(!v.gone(&watcher, &[]), "within the grace");
        v.lost = Some(Lost::new(Instant::now() - GONE_GRACE, true));
        assert!(!v.gone(&watcher, &[]), "the token is back");
        assert!(!v.is_lost(), "a flap is forgotten");
        // Really gone, while connected throughout: waited for until the flap grace.
        drop(token);
        wait_until("the token goes", || !token_alive(&watcher, &key));
        v.event(&watcher, false);
        v.lost = Some(Lost::new(Instant::now() - GONE_GRACE, true));
        assert!(!v.gone(&watcher, &[]), "within the flap grace");
        // A message of the process's own puts the judgement off: its token stays
        // missing, and it is judged once it is silent for the flap grace.
        v.lost = Some(Lost::new(Instant::now() - grace, true));
        v.heard();
        assert!(!v.gone(&watcher, &[]), "heard just now");
        assert!(v.is_lost(), "its token is still missing");
        v.lost = Some(Lost::new(Instant::now() - grace, true));
        assert!(v.gone(&watcher, &[]), "gone while connected throughout");
        // Connected now but cut off at one look since: an orphan's wait.
        v.lost = Some(Lost::new(Instant::now() - grace, false));
        assert!(!v.gone(&watcher, &[]), "it was the one cut off");
    }

    #[test]
    fn a_process_cut_off_waits_for_the_orphan_grace_unless_its_endpoints_refuse() {
        let lone = session(None, None);
        assert!(!connected(&lone));
        let mut v = Vanish::new(
            "test",
            "convoy/test/vanish/orphan".to_owned(),
            flap_grace(None),
        );
        v.lost = Some(Lost::new(Instant::now() - flap_grace(None), true));
        assert!(!v.gone(&lone, &[]), "an orphan waits");
        let port = crate::bus::free_port().unwrap();
        let refusing: SocketAddr = ([127, 0, 0, 1], port).into();
        v.lost = Some(Lost::new(Instant::now() - flap_grace(None), true));
        assert!(v.gone(&lone, &[refusing]), "nobody listens where it joined");
        v.lost = Some(Lost::new(Instant::now() - ORPHAN_GRACE, false));
        assert!(v.gone(&lone, &[]), "the orphan grace ran out");
    }

    #[test]
    fn joined_through_keeps_the_addresses_of_tcp_and_tls_endpoints() {
        let connect = [
            "tcp/127.0.0.1:7447".to_owned(),
            "tls/127.0.0.2:7448".to_owned(),
            "tcp/router:7447".to_owned(),
            "udp/127.0.0.1:7447".to_owned(),
        ];
        let addrs: Vec<SocketAddr> =
            vec![([127, 0, 0, 1], 7447).into(), ([127, 0, 0, 2], 7448).into()];
        assert_eq!(joined_through(&connect), addrs);
    }

    #[test]
    fn endpoints_refuse_only_when_every_one_refuses() {
        let listener = std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap();
        let open = listener.local_addr().unwrap();
        let port = crate::bus::free_port().unwrap();
        let closed: SocketAddr = ([127, 0, 0, 1], port).into();
        assert!(endpoints_refuse(&[closed]));
        assert!(!endpoints_refuse(&[closed, open]));
        assert!(!endpoints_refuse(&[]), "no endpoint says nothing");
    }
}
