//! The bridge's Zenoh adapter: one perception publisher per CAV, the report publisher,
//! and one inbox fed by the command, readiness, liveliness and control callbacks.

use convoy_node::{bus, BusConfig, BusError, Inbox, Malformed};
use convoy_proto::{
    decode, encode, keys, Command, Control, Fleet, Perception, Ready, RunId, StepReport, VehicleId,
};
use std::collections::BTreeMap;
use zenoh::{pubsub::Publisher, sample::SampleKind, Session, Wait};

/// What reaches the bridge's loop.
#[derive(Debug)]
pub enum Event {
    Command(Box<Command>),
    Ready(Ready),
    /// An agent's liveliness token appeared (`true`) or went away (`false`).
    Alive(VehicleId, bool),
    Control(Control),
    /// The coordinator's liveliness token went away.
    CoordinatorGone,
}

/// The open bus of one bridge.
#[derive(Debug)]
pub struct BridgeBus {
    session: Session,
    perception: BTreeMap<VehicleId, Publisher<'static>>,
    report: Publisher<'static>,
    pub inbox: Inbox<Event>,
    pub malformed: Malformed,
    // Held for their lifetime: dropping them undeclares them.
    _token: zenoh::liveliness::LivelinessToken,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _queryable: zenoh::query::Queryable<()>,
}

fn zerr(e: impl std::fmt::Display) -> BusError {
    BusError::Zenoh(e.to_string())
}

impl BridgeBus {
    pub fn open(config: &BusConfig, run: &RunId, cavs: &[VehicleId]) -> Result<Self, BusError> {
        let session = config.open()?;
        let inbox = Inbox::new();
        let malformed = Malformed::default();
        let mut subscribers = Vec::new();

        let (tx, bad) = (inbox.sender(), malformed.clone());
        subscribers.push(
            session
                .declare_subscriber(keys::commands(run))
                .callback(move |s| match decode::<Command>(&s.payload().to_bytes()) {
                    Ok(c) if keys::vehicle_of(s.key_expr().as_str()).as_ref() == Some(&c.id) => {
                        let _ = tx.send(Event::Command(Box::new(c)));
                    }
                    Ok(c) => bad.count(
                        s.key_expr().as_str(),
                        &format!("command of {} on another vehicle's key", c.id),
                    ),
                    Err(e) => bad.count(s.key_expr().as_str(), &e),
                })
                .wait()
                .map_err(zerr)?,
        );
        let (tx, bad) = (inbox.sender(), malformed.clone());
        subscribers.push(
            session
                .declare_subscriber(keys::readies(run))
                .callback(move |s| match decode::<Ready>(&s.payload().to_bytes()) {
                    Ok(r) => {
                        let _ = tx.send(Event::Ready(r));
                    }
                    Err(e) => bad.count(s.key_expr().as_str(), &e),
                })
                .wait()
                .map_err(zerr)?,
        );
        let (tx, bad) = (inbox.sender(), malformed.clone());
        subscribers.push(
            session
                .declare_subscriber(keys::control(run))
                .callback(move |s| match decode::<Control>(&s.payload().to_bytes()) {
                    Ok(c) => {
                        let _ = tx.send(Event::Control(c));
                    }
                    Err(e) => bad.count(s.key_expr().as_str(), &e),
                })
                .wait()
                .map_err(zerr)?,
        );
        let tx = inbox.sender();
        subscribers.push(
            session
                .liveliness()
                .declare_subscriber(keys::agents_alive(run))
                .history(true)
                .callback(move |s| {
                    if let Some(id) = keys::vehicle_of(s.key_expr().as_str()) {
                        let _ = tx.send(Event::Alive(id, s.kind() == SampleKind::Put));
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
                    if s.kind() == SampleKind::Delete {
                        let _ = tx.send(Event::CoordinatorGone);
                    }
                })
                .wait()
                .map_err(zerr)?,
        );
        let fleet = encode(&Fleet {
            cavs: cavs.to_vec(),
        });
        let fleet_key = keys::fleet(run);
        let queryable = session
            .declare_queryable(fleet_key.clone())
            .callback(move |q| {
                let _ = q.reply(fleet_key.clone(), fleet.clone()).wait();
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
            _token: token,
            _subscribers: subscribers,
            _queryable: queryable,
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

    /// Whether the coordinator's liveliness token exists now.
    pub fn coordinator_alive(&self, run: &RunId) -> bool {
        self.session
            .liveliness()
            .get(keys::coordinator_alive(run))
            .timeout(std::time::Duration::from_millis(500))
            .wait()
            .map(|replies| replies.recv().is_ok())
            .unwrap_or(false)
    }
}
