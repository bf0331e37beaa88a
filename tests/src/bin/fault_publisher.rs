//! Fault fixture: connects to a run's bus and publishes payloads that are not valid
//! messages on the keys it is given, `convoy-fault-publisher ENDPOINT COUNT KEY...`; or
//! forges well-formed commands a CAV cannot reach, answering every perception of the
//! vehicle it names, `convoy-fault-publisher forge ENDPOINT RUN VEH SECONDS` (teleports,
//! not-a-number poses, sideways jumps, reversing, lane jumps in turn); or, with
//! `forge-perception` in place of `forge`, answers every perception of the vehicle with
//! a copy for the next step whose run constants differ and with a beacon in its name
//! for a step far outside the protocol's window, beside it on V2V.

use anyhow::{bail, Context, Result};
use convoy_node::BusConfig;
use std::time::Duration;
use zenoh::Wait;

fn main() -> Result<()> {
    convoy_node::bus::size_runtime();
    let args: Vec<String> = std::env::args().skip(1).collect();
    if let [mode, endpoint, run, vehicle, seconds] = args.as_slice() {
        if mode == "forge" {
            return forge(endpoint, run, vehicle, seconds.parse().context("SECONDS")?);
        }
        if mode == "forge-perception" {
            let seconds = seconds.parse().context("SECONDS")?;
            return forge_perception(endpoint, run, vehicle, seconds);
        }
    }
    let [endpoint, count, keys @ ..] = args.as_slice() else {
        bail!("usage: convoy-fault-publisher ENDPOINT COUNT KEY...");
    };
    if keys.is_empty() {
        bail!("no keys given");
    }
    let count: u32 = count.parse().context("COUNT")?;
    let session = BusConfig::connect_to(endpoint).open()?;
    std::thread::sleep(Duration::from_millis(500));
    for i in 0..count {
        for key in keys {
            // Garbage of a few shapes: empty, random bytes, a wrong protocol version.
            let payload: Vec<u8> = match i % 3 {
                0 => Vec::new(),
                1 => vec![0xff; 7 + i as usize],
                _ => vec![0x09, 0x00, 0x01],
            };
            session
                .put(key.as_str(), payload)
                .wait()
                .map_err(|e| anyhow::anyhow!("put {key}: {e}"))?;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(300));
    let _ = session.close().wait();
    Ok(())
}

/// Answers each perception of `vehicle` with a forged command of the same step.
fn forge(endpoint: &str, run: &str, vehicle: &str, seconds: f64) -> Result<()> {
    use convoy_proto::{encode, keys, Command};
    let tap = Tap::open(endpoint, run, vehicle)?;
    let command_key = keys::command(&tap.run, &tap.id);
    let id = tap.id.clone();
    tap.answer(seconds, |session, p, sent| {
        let e = &p.ego;
        let mut c = Command {
            episode: p.episode,
            step: p.step,
            id: id.clone(),
            x: e.x + e.speed * p.timing.dt,
            y: e.y,
            heading: 0.0,
            lane: e.lane,
            planned_speed: e.speed,
            target_lane: e.lane,
            target_speed: e.speed,
            neighbours: Default::default(),
            position_error: 0.0,
            decision: None,
            health: Default::default(),
        };
        match sent % 5 {
            0 => c.x = e.x + 50.0,
            1 => c.y = f64::NAN,
            2 => c.y = e.y + 3.0,
            3 => c.x = e.x - 5.0,
            _ => c.lane = e.lane.saturating_add(2),
        }
        session
            .put(command_key.as_str(), encode(&c))
            .wait()
            .map_err(|e| anyhow::anyhow!("put: {e}"))?;
        Ok(true)
    })
}

/// Answers each perception of `vehicle` with a forged perception of the next step that
/// changes the run's beacon period, and a beacon of another CAV for a step far ahead.
fn forge_perception(endpoint: &str, run: &str, vehicle: &str, seconds: f64) -> Result<()> {
    use convoy_proto::{encode, keys, Beacon, TaskKind, V2v, VehicleId};
    let tap = Tap::open(endpoint, run, vehicle)?;
    let perception_key = keys::perception(&tap.run, &tap.id);
    let tap_run = tap.run.clone();
    tap.answer(seconds, |session, mut p, _| {
        // Our own copies come back too: only the bridge's (unchanged beacon period).
        if p.timing.beacon_every > 8 {
            return Ok(false);
        }
        let cell = keys::cell_of(p.ego.x, p.timing.radio_range / 3.0);
        let beacon = V2v::Beacon(Beacon {
            episode: u32::MAX,
            step: u64::MAX,
            id: VehicleId::cav(2),
            x: p.ego.x + 5.0,
            y: p.ego.y,
            speed: 0.0,
            lane: p.ego.lane,
            target_lane: p.ego.lane,
            target_speed: 0.0,
            task: TaskKind::Avoid,
            enclosed: false,
        });
        session
            .put(
                keys::beacon(&tap_run, cell, &VehicleId::cav(2)),
                encode(&beacon),
            )
            .wait()
            .map_err(|e| anyhow::anyhow!("put: {e}"))?;
        p.step += 1;
        p.timing.beacon_every += 10;
        session
            .put(perception_key.as_str(), encode(&p))
            .wait()
            .map_err(|e| anyhow::anyhow!("put: {e}"))?;
        Ok(true)
    })
}

/// The perceptions of one vehicle, heard on a run's bus.
struct Tap {
    session: zenoh::Session,
    run: convoy_proto::RunId,
    id: convoy_proto::VehicleId,
    rx: std::sync::mpsc::Receiver<convoy_proto::Perception>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Tap {
    fn open(endpoint: &str, run: &str, vehicle: &str) -> Result<Self> {
        use convoy_proto::{decode, keys, Perception, RunId, VehicleId};
        let run: RunId = run.parse().map_err(|e| anyhow::anyhow!("RUN: {e}"))?;
        let id: VehicleId = vehicle.parse().map_err(|e| anyhow::anyhow!("VEH: {e}"))?;
        let session = BusConfig::connect_to(endpoint).open()?;
        let (tx, rx) = std::sync::mpsc::channel::<Perception>();
        let sub = session
            .declare_subscriber(keys::perception(&run, &id))
            .callback(move |s| {
                if let Ok(p) = decode::<Perception>(&s.payload().to_bytes()) {
                    let _ = tx.send(p);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribe: {e}"))?;
        Ok(Self {
            session,
            run,
            id,
            rx,
            _sub: sub,
        })
    }

    /// Calls `forge` with each perception for `seconds` (with how many it forged so
    /// far; it says whether it forged one), then prints the count.
    fn answer(
        self,
        seconds: f64,
        mut forge: impl FnMut(&zenoh::Session, convoy_proto::Perception, u64) -> Result<bool>,
    ) -> Result<()> {
        let end = std::time::Instant::now() + Duration::from_secs_f64(seconds);
        let mut sent = 0u64;
        while std::time::Instant::now() < end {
            let Ok(p) = self.rx.recv_timeout(Duration::from_millis(100)) else {
                continue;
            };
            if forge(&self.session, p, sent)? {
                sent += 1;
            }
        }
        println!("forged {sent}");
        let _ = self.session.close().wait();
        Ok(())
    }
}
