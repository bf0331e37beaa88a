//! The bridge's Zenoh adapter: one perception publisher per CAV, the report publisher,
//! and one inbox fed by the command, readiness, liveliness and control callbacks.

use crate::claims::ClaimBook;
use convoy_node::subscribe::{subscribe, Counters};
use convoy_node::{bus, BusConfig, BusError, Inbox, Malformed};
use convoy_proto::{
    caps, decode_within, encode, keys, Claim, ClaimReply, Command, Control, Credentials, Fleet,
    Perception, Ready, RunId, StepReport, VehicleId,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;
use zenoh::{pubsub::Publisher, sample::SampleKind, Session, Wait};

/// What reaches the bridge's loop.
#[derive(Debug)]
pub enum Event {
    Command(Box<Command>),
    Ready(Ready),
    /// An agent's liveliness token appeared (`true`) or went away (`false`).
    Alive(VehicleId, bool),
    Control(Control),
    /// The coordinator's liveliness token appeared (`true`: again, after a flap) or
    /// went away (`false`).
    Coordinator(bool),
}

/// The open bus of one bridge.
#[derive(Debug)]
pub struct BridgeBus {
    session: Session,
    perception: BTreeMap<VehicleId, Publisher<'static>>,
    report: Publisher<'static>,
    pub inbox: Inbox<Event>,
    pub malformed: Malformed,
    claims: Arc<Mutex<ClaimBook>>,
    // Held for their lifetime: dropping them undeclares them.
    _token: zenoh::liveliness::LivelinessToken,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
}

/// Every CAV's certificate and key from the enrolment folder `dir`, read once at start
/// (a missing one is an error now, not a replica that cannot connect later).
fn load_credentials(
    dir: &Path,
    cavs: &[VehicleId],
) -> Result<BTreeMap<VehicleId, Credentials>, BusError> {
    let read = |file: PathBuf| {
        std::fs::read_to_string(&file)
            .map_err(|e| BusError::Config(format!("--enrol: cannot read {}: {e}", file.display())))
    };
    cavs.iter()
        .map(|id| {
            // A signing key goes along when the run signs beacons (the folder has it).
            let sign = convoy_node::sign::key_file(dir, id);
            let sign_key = match std::fs::read(&sign) {
                Ok(bytes) => Some(convoy_node::sign::hex(&bytes)),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
                Err(e) => {
                    return Err(BusError::Config(format!(
                        "--enrol: cannot read {}: {e}",
                        sign.display()
                    )))
                }
            };
            let credentials = Credentials {
                cert_pem: read(dir.join(format!("{id}.pem")))?,
                key_pem: read(dir.join(format!("{id}.key")))?,
                sign_key,
            };
            Ok((id.clone(), credentials))
        })
        .collect()
}

/// Answers a query off Zenoh's callback thread: a blocking reply inside the callback
/// would wait for the very runtime thread it holds (a process has one, `RUNTIME`).
fn reply_later(q: zenoh::query::Query, key: String, payload: Vec<u8>) {
    let spawned = std::thread::Builder::new()
        .name("reply".into())
        .spawn(move || {
            if let Err(e) = q.reply(key, payload).wait() {
                tracing::debug!(%e, "cannot answer a query");
            }
        });
    if let Err(e) = spawned {
        tracing::warn!(%e, "cannot answer a query: no thread");
    }
}

fn zerr(e: impl std::fmt::Display) -> BusError {
    BusError::Zenoh(e.to_string())
}

impl BridgeBus {
    /// `slots`: every CAV of the run and its departure x; `radio_range` the radio's reach;
    /// `convoy_cavs` the CAVs per convoy (the fleet query's answer).
    pub fn open(
        config: &BusConfig,
        run: &RunId,
        slots: &[(VehicleId, f64)],
        radio_range: f64,
        convoy_cavs: u32,
        enrol: Option<&Path>,
    ) -> Result<Self, BusError> {
        let cavs: Vec<VehicleId> = slots.iter().map(|(id, _)| id.clone()).collect();
        let cavs = cavs.as_slice();
        let credentials = match enrol {
            Some(dir) => Some(Arc::new(load_credentials(dir, cavs)?)),
            None => None,
        };
        let start_x: Vec<f64> = slots.iter().map(|(_, x)| *x).collect();
        let session = config.open()?;
        let inbox = Inbox::new();
        let malformed = Malformed::default();
        let mut subscribers = Vec::new();

        let counters = Counters {
            malformed: malformed.clone(),
            samples: None,
        };
        let tx = inbox.sender();
        subscribers.push(subscribe(
            &session,
            keys::commands(run),
            caps::COMMAND,
            &counters,
            move |key, c: Command| {
                if keys::vehicle_of(key).as_ref() != Some(&c.id) {
                    return Err((
                        convoy_node::inbox::Why::WrongSender,
                        format!("command of {} on another vehicle's key", c.id),
                    ));
                }
                let _ = tx.send(Event::Command(Box::new(c)));
                Ok(())
            },
        )?);
        let tx = inbox.sender();
        subscribers.push(subscribe(
            &session,
            keys::readies(run),
            caps::READY,
            &counters,
            move |_, r: Ready| {
                let _ = tx.send(Event::Ready(r));
                Ok(())
            },
        )?);
        let tx = inbox.sender();
        subscribers.push(subscribe(
            &session,
            keys::control(run),
            caps::CONTROL,
            &counters,
            move |_, c: Control| {
                let _ = tx.send(Event::Control(c));
                Ok(())
            },
        )?);
        let claims = Arc::new(Mutex::new(ClaimBook::new(cavs.to_vec())));
        let (tx, book) = (inbox.sender(), claims.clone());
        subscribers.push(
            session
                .liveliness()
                .declare_subscriber(keys::agents_alive(run))
                .history(true)
                .callback(move |s| {
                    if let Some(id) = keys::vehicle_of(s.key_expr().as_str()) {
                        let alive = s.kind() == SampleKind::Put;
                        book.lock().unwrap_or_else(PoisonError::into_inner).alive(
                            &id,
                            alive,
                            Instant::now(),
                        );
                        let _ = tx.send(Event::Alive(id, alive));
                    }
                })
                .wait()
                .map_err(zerr)?,
        );
        let tx = inbox.sender();
        subscribers.push(
            session
                .liveliness()
                .declare_subscriber(keys::coordinator_alive(run))
                .callback(move |s| {
                    let _ = tx.send(Event::Coordinator(s.kind() == SampleKind::Put));
                })
                .wait()
                .map_err(zerr)?,
        );
        let (fleet_key, book, all) = (keys::fleet(run), claims.clone(), cavs.to_vec());
        let fleet = session
            .declare_queryable(fleet_key.clone())
            .callback(move |q| {
                let claims = book
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner)
                    .held(Instant::now());
                let fleet = Fleet {
                    cavs: all.clone(),
                    claims,
                    start_x: start_x.clone(),
                    radio_range,
                    convoy_cavs,
                };
                reply_later(q, fleet_key.clone(), encode(&fleet));
            })
            .wait()
            .map_err(zerr)?;
        let (claim_key, book, bad) = (keys::claim(run), claims.clone(), malformed.clone());
        let claim = session
            .declare_queryable(claim_key.clone())
            .callback(move |q| {
                let request = q
                    .payload()
                    .map(|p| decode_within::<Claim>(&p.to_bytes(), caps::CLAIM))
                    .transpose();
                match request {
                    Ok(Some(c)) => {
                        let reply = book
                            .lock()
                            .unwrap_or_else(PoisonError::into_inner)
                            .claim(&c.claimant, Instant::now());
                        // Logged before the credentials join it (their Debug hides the
                        // key; the log does not need to see them at all).
                        tracing::info!(claimant = %c.claimant, ?reply, "claim");
                        let reply = match (reply, &credentials) {
                            (ClaimReply::Granted(vehicle), Some(all)) => match all.get(&vehicle) {
                                Some(credentials) => ClaimReply::Enrolled {
                                    vehicle,
                                    credentials: credentials.clone(),
                                },
                                None => ClaimReply::Granted(vehicle),
                            },
                            (reply, _) => reply,
                        };
                        reply_later(q, claim_key.clone(), encode(&reply));
                    }
                    Ok(None) => bad.count(&claim_key, &"a claim without a payload"),
                    Err(e) => bad.count(&claim_key, &e),
                }
            })
            .wait()
            .map_err(zerr)?;

        let mut perception = BTreeMap::new();
        for id in cavs {
            perception.insert(
                id.clone(),
                bus::step_publisher(&session, keys::perception(run, id))?,
            );
        }
        let report = bus::step_publisher(&session, keys::report(run))?;
        let token = session
            .liveliness()
            .declare_token(keys::bridge_alive(run))
            .wait()
            .map_err(zerr)?;
        Ok(Self {
            session,
            perception,
            report,
            inbox,
            malformed,
            claims,
            _token: token,
            _subscribers: subscribers,
            _queryables: vec![fleet, claim],
        })
    }

    pub fn send_perception(&self, p: &Perception) -> Result<(), BusError> {
        match self.perception.get(&p.ego.id) {
            Some(publisher) => bus::put(publisher, encode(p)),
            None => Err(BusError::Zenoh(format!(
                "no perception publisher for {}",
                p.ego.id
            ))),
        }
    }

    pub fn send_report(&self, r: &StepReport) -> Result<(), BusError> {
        bus::put(&self.report, encode(r))
    }

    /// `id`'s agent answered (its command reached the bridge): it holds its claim even
    /// without its token ([`ClaimBook::answered`]).
    pub fn answered(&self, id: &VehicleId) {
        self.claims
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .answered(id, Instant::now());
    }

    /// Whether `id`'s agent has subscribed to its perception, and the coordinator (when
    /// one is expected) to the reports.
    pub fn perception_matched(&self, id: &VehicleId) -> bool {
        self.perception
            .get(id)
            .and_then(|p| p.matching_status().wait().ok())
            .is_some_and(|m| m.matching())
    }

    pub fn report_matched(&self) -> bool {
        self.report
            .matching_status()
            .wait()
            .is_ok_and(|m| m.matching())
    }

    /// The Zenoh session (to watch the coordinator's token).
    pub fn session(&self) -> &Session {
        &self.session
    }
}
