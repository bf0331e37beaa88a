//! The agent's Zenoh adapter: its perception, every V2V key, control and liveliness
//! feed one inbox; beacon, command and readiness publishers.

use convoy_node::inbox::Why;
use convoy_node::subscribe::{subscribe, subscribe_opened, Counters};
use convoy_node::{bus, sign::Signing, BusConfig, BusError, Inbox, Malformed};
use convoy_proto::{
    caps, decode_within, encode, keys, Claim, ClaimReply, Command, Control, Credentials, Fleet,
    Perception, Ready, RunId, V2v, VehicleId,
};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::{pubsub::Publisher, sample::SampleKind, Session, Wait};

/// Cells per radio reach: a cell is a third of it.
pub const CELLS_PER_RANGE: f64 = 3.0;

/// Cells subscribed to on either side of this CAV's: a sender in range is at most three
/// cells away, so one more on each side is subscribed a whole cell (20 m, most of a
/// second) ahead of need — declarations have travelled long before a beacon there
/// matters — and the window (about ±100 m) reaches no farther than it must.
const CELLS_AROUND: i64 = 4;

/// What reaches the agent's loop.
#[derive(Debug)]
pub enum Event {
    Perception(Box<Perception>),
    V2v(V2v),
    Control(Control),
    /// Another agent's liveliness token went away.
    PeerGone(VehicleId),
    /// The bridge's token appeared (`true`) or went away.
    Bridge(bool),
    /// The coordinator's token appeared (`true`) or went away.
    Coordinator(bool),
}

/// The open bus of one agent.
#[derive(Debug)]
pub struct AgentBus {
    session: Session,
    run: RunId,
    /// V2V by road cell: the cells subscribed to (around this CAV) and published on.
    cells: BTreeMap<i64, zenoh::pubsub::Subscriber<()>>,
    cell_publishers: BTreeMap<i64, Publisher<'static>>,
    /// The cell size, m (a third of the radio's reach); `None` before the fleet is known.
    cell_m: Option<f64>,
    v2v_tx: std::sync::mpsc::Sender<Event>,
    /// Every sample the subscriber callbacks received.
    samples: Arc<AtomicU64>,
    command: Publisher<'static>,
    ready: Publisher<'static>,
    pub inbox: Inbox<Event>,
    pub malformed: Malformed,
    token: Option<zenoh::liveliness::LivelinessToken>,
    id: VehicleId,
    /// `--sign-beacons`: sign what this CAV sends, check what it hears.
    signing: Option<Signing>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

fn zerr(e: impl std::fmt::Display) -> BusError {
    BusError::Zenoh(e.to_string())
}

/// Opens the agent's Zenoh session.
pub fn connect(config: &BusConfig) -> Result<Session, BusError> {
    config.open()
}

/// How a claim ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ClaimOutcome {
    /// The id, and its certificate and key when the bridge enrols (a secure fleet).
    Granted(VehicleId, Option<Credentials>),
    /// Every CAV of the run is held.
    NoneLeft(Vec<VehicleId>),
    /// No bridge answered in time.
    NoBridge,
}

/// This process as a claimant: its host name (a container's is its id, kept across a
/// restart in place) and its process id (1 in a container; tells processes on one host
/// apart).
pub fn claimant() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".to_owned());
    format!("{host}:{}", std::process::id())
}

/// Asks the bridge for a free CAV id of the run until it grants one, says none is left,
/// or `timeout` passes. A `Wait` answer (the id this claimant held is still live) is
/// asked again.
pub fn claim(
    session: &Session,
    run: &RunId,
    claimant: &str,
    timeout: Duration,
) -> Result<ClaimOutcome, BusError> {
    let deadline = Instant::now() + timeout;
    let request = encode(&Claim {
        claimant: claimant.to_owned(),
    });
    let mut said_wait = false;
    while Instant::now() < deadline {
        let replies = session
            .get(keys::claim(run))
            .payload(request.clone())
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(zerr)?;
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else {
                continue;
            };
            match decode_within::<ClaimReply>(&sample.payload().to_bytes(), caps::CLAIM) {
                Ok(ClaimReply::Wait(why)) => {
                    if !said_wait {
                        tracing::info!(%why, "claim: waiting");
                        said_wait = true;
                    }
                }
                Ok(ClaimReply::Granted(id)) => return Ok(ClaimOutcome::Granted(id, None)),
                Ok(ClaimReply::Enrolled {
                    vehicle,
                    credentials,
                }) => return Ok(ClaimOutcome::Granted(vehicle, Some(credentials))),
                Ok(ClaimReply::NoneLeft { cavs }) => return Ok(ClaimOutcome::NoneLeft(cavs)),
                Err(e) => tracing::warn!(%e, "malformed claim reply"),
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(ClaimOutcome::NoBridge)
}

impl AgentBus {
    /// Declares vehicle `id`'s subscribers and publishers on `session`.
    /// With `signing`, every beacon sent is signed and every one heard checked.
    pub fn open(
        session: Session,
        run: &RunId,
        id: &VehicleId,
        signing: Option<Signing>,
    ) -> Result<Self, BusError> {
        let inbox = Inbox::new();
        let malformed = Malformed::default();
        let samples = Arc::new(AtomicU64::new(0));
        let mut subs = Vec::new();

        let counters = Counters {
            malformed: malformed.clone(),
            samples: Some(samples.clone()),
        };
        let tx = inbox.sender();
        subs.push(subscribe(
            &session,
            keys::perception(run, id),
            caps::PERCEPTION,
            &counters,
            move |_, p: Perception| {
                let _ = tx.send(Event::Perception(Box::new(p)));
                Ok(())
            },
        )?);
        let tx = inbox.sender();
        subs.push(subscribe(
            &session,
            keys::control(run),
            caps::CONTROL,
            &counters,
            move |_, c: Control| {
                let _ = tx.send(Event::Control(c));
                Ok(())
            },
        )?);
        let tx = inbox.sender();
        subs.push(
            session
                .liveliness()
                .declare_subscriber(keys::bridge_alive(run))
                .history(true)
                .callback(move |s| {
                    let _ = tx.send(Event::Bridge(s.kind() == SampleKind::Put));
                })
                .wait()
                .map_err(zerr)?,
        );
        let tx = inbox.sender();
        subs.push(
            session
                .liveliness()
                .declare_subscriber(keys::coordinator_alive(run))
                .callback(move |s| {
                    let _ = tx.send(Event::Coordinator(s.kind() == SampleKind::Put));
                })
                .wait()
                .map_err(zerr)?,
        );
        Ok(Self {
            cells: BTreeMap::new(),
            cell_publishers: BTreeMap::new(),
            cell_m: None,
            v2v_tx: inbox.sender(),
            samples,
            command: bus::step_publisher(&session, keys::command(run, id))?,
            ready: bus::step_publisher(&session, keys::ready(run, id))?,
            session,
            run: run.clone(),
            inbox,
            malformed,
            token: None,
            id: id.clone(),
            signing,
            _subscribers: subs,
        })
    }

    /// Asks the bridge for the fleet until it answers or `timeout` passes.
    pub fn fleet(&self, timeout: Duration) -> Result<Option<Fleet>, BusError> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            let replies = self
                .session
                .get(keys::fleet(&self.run))
                .timeout(Duration::from_millis(500))
                .wait()
                .map_err(zerr)?;
            while let Ok(reply) = replies.recv() {
                match reply.result() {
                    Ok(sample) => {
                        match decode_within::<Fleet>(&sample.payload().to_bytes(), caps::FLEET) {
                            Ok(f) => return Ok(Some(f)),
                            Err(e) => self.malformed.count(sample.key_expr().as_str(), &e),
                        }
                    }
                    Err(e) => tracing::debug!(?e, "fleet query error reply"),
                }
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(None)
    }

    /// The Zenoh session (for the memory client).
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// The key of the coordinator's liveliness token.
    pub fn coordinator_key(&self) -> String {
        keys::coordinator_alive(&self.run)
    }

    /// The key of the bridge's liveliness token.
    pub fn bridge_key(&self) -> String {
        keys::bridge_alive(&self.run)
    }

    /// Declares this agent's liveliness token: from now on the bridge waits for it.
    pub fn declare_alive(&mut self) -> Result<(), BusError> {
        let token = self
            .session
            .liveliness()
            .declare_token(keys::agent_alive(&self.run, &self.id))
            .wait()
            .map_err(zerr)?;
        self.token = Some(token);
        Ok(())
    }

    /// Watches the liveliness of `peers` (this CAV's convoy): one whose token goes is
    /// forgotten at once ([`Event::PeerGone`]). One token key each, not every agent's:
    /// with a wildcard, N agents starting together make the router deliver N² token
    /// declarations, which at 256 agents on 2 cores kept some of them from coming up.
    /// A peer of another convoy that goes silent leaves the graph by its age and the
    /// rosters by the bridge's own liveliness view.
    pub fn watch_peers(&mut self, peers: &[VehicleId]) -> Result<(), BusError> {
        for peer in peers.iter().filter(|p| **p != self.id) {
            let (tx, n) = (self.inbox.sender(), self.samples.clone());
            let sub = self
                .session
                .liveliness()
                .declare_subscriber(keys::agent_alive(&self.run, peer))
                .callback(move |s| {
                    n.fetch_add(1, Ordering::Relaxed);
                    if s.kind() == SampleKind::Delete {
                        if let Some(id) = keys::vehicle_of(s.key_expr().as_str()) {
                            let _ = tx.send(Event::PeerGone(id));
                        }
                    }
                })
                .wait()
                .map_err(zerr)?;
            self._subscribers.push(sub);
        }
        Ok(())
    }

    /// Every sample the subscriber callbacks received so far.
    pub fn samples(&self) -> u64 {
        self.samples.load(Ordering::Relaxed)
    }

    /// Starts V2V by road cells (a third of the radio's reach `radio_range`), around `x`.
    pub fn use_cells(&mut self, radio_range: f64, x: f64) -> Result<(), BusError> {
        self.cell_m = Some((radio_range / CELLS_PER_RANGE).max(1.0));
        self.follow(x)
    }

    /// Keeps the subscriptions to the cells around `x` (a CAV that moved into another
    /// cell subscribes to the next one and drops the farthest).
    pub fn follow(&mut self, x: f64) -> Result<(), BusError> {
        let Some(cell_m) = self.cell_m else {
            return Ok(());
        };
        let here = keys::cell_of(x, cell_m);
        self.cells
            .retain(|c, _| (c - here).abs() <= CELLS_AROUND + 1);
        self.cell_publishers.retain(|c, _| (c - here).abs() <= 1);
        for cell in here - CELLS_AROUND..=here + CELLS_AROUND {
            if self.cells.contains_key(&cell) {
                continue;
            }
            let (tx, me, signing) = (self.v2v_tx.clone(), self.id.clone(), self.signing.clone());
            let counters = Counters {
                malformed: self.malformed.clone(),
                samples: Some(self.samples.clone()),
            };
            // The sender is the key's last chunk; a signed beacon is its message and
            // the signature after it, checked before the message is decoded.
            let not_a_vehicle = || (Why::WrongSender, "not a vehicle's key".to_owned());
            let open = move |key: &str, payload: &[u8]| {
                let sender = keys::vehicle_of(key).ok_or_else(not_a_vehicle)?;
                if sender == me {
                    return Ok(None);
                }
                match &signing {
                    None if payload.len() > caps::BEACON => {
                        Err((Why::TooLarge, format!("a {} B beacon", payload.len())))
                    }
                    None => Ok(Some(payload.len())),
                    Some(signing) => signing
                        .open(&sender, payload)
                        .map(|m| Some(m.len()))
                        .map_err(|reason| (Why::BadSignature, reason)),
                }
            };
            let deliver = move |key: &str, v: V2v| {
                let sender = keys::vehicle_of(key).ok_or_else(not_a_vehicle)?;
                let from = match &v {
                    V2v::Hello(id) => id,
                    V2v::Beacon(b) => &b.id,
                    V2v::Target(t) => &t.id,
                };
                if *from != sender {
                    return Err((
                        Why::WrongSender,
                        format!("{from} speaking on {sender}'s key"),
                    ));
                }
                let _ = tx.send(Event::V2v(v));
                Ok(())
            };
            let sub = subscribe_opened(
                &self.session,
                keys::beacons_in(&self.run, cell),
                caps::BEACON + convoy_node::sign::SIGNATURE_LEN,
                &counters,
                open,
                deliver,
            )?;
            self.cells.insert(cell, sub);
        }
        Ok(())
    }

    /// Publishes on the V2V key of the cell of `x`, this CAV's position.
    pub fn send_v2v(&mut self, x: f64, v: &V2v) -> Result<(), BusError> {
        let cell = keys::cell_of(x, self.cell_m.unwrap_or(20.0));
        if !self.cell_publishers.contains_key(&cell) {
            let p = bus::step_publisher(&self.session, keys::beacon(&self.run, cell, &self.id))?;
            self.cell_publishers.insert(cell, p);
        }
        match self.cell_publishers.get(&cell) {
            Some(p) => bus::put(
                p,
                match &self.signing {
                    Some(signing) => signing.seal(encode(v)),
                    None => encode(v),
                },
            ),
            None => Ok(()),
        }
    }

    pub fn send_command(&self, c: &Command) -> Result<(), BusError> {
        bus::put(&self.command, encode(c))
    }

    pub fn send_ready(&self, r: &Ready) -> Result<(), BusError> {
        bus::put(&self.ready, encode(r))
    }
}
