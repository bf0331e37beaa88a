//! The radio channel: which V2V beacons arrive. The bridge asks it for every CAV's
//! roster (whose beacon the CAV receives at a step) and tells the agents; it never
//! relays beacons itself, and an agent discards every beacon that is not on its roster.
//!
//! Per directed link (sender → receiver) and beacon step, in this order: range (the
//! longitudinal distance, as the reference measures it); scheduled cuts of a vehicle or
//! a pair and partitions; independent loss with probability `loss`; a Gilbert-Elliott
//! burst channel (a good and a bad state per link, with their transition probabilities
//! and a loss in each). Every random draw comes from a stream keyed by (seed, step,
//! sender, receiver), so that changing one link's setting, or one vehicle's range,
//! reshuffles no other link. A delay of `d` steps puts a beacon sent at step `s` on the
//! rosters of step `s + d`.

use crate::rng::SplitMix64;
use crate::world::{ByX, WINDOW_SLACK};
use convoy_proto::{BeaconCount, VehicleId};
use convoy_scenario::channel::{ChannelSettings, CutTarget};
use std::collections::{BTreeMap, BTreeSet, VecDeque};

/// The channel's faults (a scenario's `[channel]`; the flags `--loss`, `--burst`,
/// `--delay`, `--cut`, `--partition`, `--channel FILE`). All off by default.
/// A cut whose `lead` has been resolved (every convoy's lead), for its window of steps.
#[derive(Debug, Clone)]
struct ActiveCut {
    from_step: u64,
    until_step: u64,
    a: Vec<VehicleId>,
    /// `None`: every link of `a`.
    b: Option<Vec<VehicleId>>,
}

/// The rosters of one step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Rosters {
    /// Receiver → the senders whose beacon of `sent` it receives now, in id order.
    pub by_receiver: BTreeMap<VehicleId, Vec<VehicleId>>,
    /// The beacon step the beacons were sent at; `None`: this step delivers none.
    pub sent: Option<u64>,
}

/// The channel of one episode.
#[derive(Debug)]
pub struct RadioChannel {
    range: f64,
    beacon_every: u32,
    dt: f64,
    seed: u64,
    settings: ChannelSettings,
    cuts: Vec<ActiveCut>,
    /// Per link: (last beacon step evolved, in the bad state).
    burst_state: BTreeMap<(VehicleId, VehicleId), (u64, bool)>,
    /// Decided at the send step, delivered `delay` steps later.
    in_flight: VecDeque<(u64, BTreeMap<VehicleId, Vec<VehicleId>>)>,
    counts: BTreeMap<VehicleId, (u64, u64)>,
}

/// Draw kinds, so that one link's draws of one step are independent of each other.
const DRAW_LOSS: u64 = 1;
const DRAW_BURST_STATE: u64 = 2;
const DRAW_BURST_LOSS: u64 = 3;

fn id_hash(id: &VehicleId) -> u64 {
    id.as_str().bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

impl RadioChannel {
    /// Range only, beacons every `beacon_every` steps.
    pub fn new(range: f64, beacon_every: u32) -> Self {
        Self::with_faults(range, beacon_every, 0.025, 0, ChannelSettings::default())
    }

    /// The channel of `settings` for one episode of `seed`, steps of `dt` seconds.
    pub fn with_faults(
        range: f64,
        beacon_every: u32,
        dt: f64,
        seed: u64,
        settings: ChannelSettings,
    ) -> Self {
        Self {
            range,
            beacon_every: beacon_every.max(1),
            dt,
            seed,
            settings,
            cuts: Vec::new(),
            burst_state: BTreeMap::new(),
            in_flight: VecDeque::new(),
            counts: BTreeMap::new(),
        }
    }

    pub fn is_beacon_step(&self, step: u64) -> bool {
        step.is_multiple_of(u64::from(self.beacon_every))
    }

    /// The channel's delay, steps.
    pub fn delay(&self) -> u32 {
        self.settings.delay
    }

    /// A uniform draw in [0, 1) of one link at one step.
    fn draw(&self, step: u64, from: &VehicleId, to: &VehicleId, kind: u64) -> f64 {
        let key = self.seed
            ^ SplitMix64::new(step).next_u64().rotate_left(7)
            ^ SplitMix64::new(id_hash(from)).next_u64().rotate_left(23)
            ^ SplitMix64::new(id_hash(to) ^ 0x5bd1_e995)
                .next_u64()
                .rotate_left(41)
            ^ kind.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        SplitMix64::new(key).next_f64()
    }

    /// The cuts whose window holds `step`, resolving `lead` (each convoy's) when one
    /// starts.
    fn update_cuts(&mut self, step: u64, leads: &[VehicleId]) {
        let dt = self.dt;
        let to_step = |s: f64| (s / dt - 1e-9).ceil().max(0.0) as u64;
        for spec in &self.settings.cut {
            let from_step = to_step(spec.at_s);
            if from_step != step {
                continue;
            }
            let resolve = |t: &CutTarget| match t {
                CutTarget::Lead => leads.to_vec(),
                CutTarget::Vehicle(v) => vec![v.clone()],
            };
            self.cuts.push(ActiveCut {
                from_step,
                until_step: to_step(spec.at_s + spec.duration_s),
                a: resolve(&spec.vehicle),
                b: spec.with.as_ref().map(resolve),
            });
            tracing::info!(step, cut = ?spec, "channel cut starts");
        }
        self.cuts.retain(|c| step < c.until_step);
    }

    /// Whether a scheduled cut or partition takes the link down at `step`.
    fn scheduled_down(&self, step: u64, from: &VehicleId, to: &VehicleId) -> bool {
        let cut = self.cuts.iter().any(|c| {
            step >= c.from_step
                && match &c.b {
                    Some(b) => {
                        (c.a.contains(from) && b.contains(to))
                            || (c.a.contains(to) && b.contains(from))
                    }
                    None => c.a.contains(from) || c.a.contains(to),
                }
        });
        let t = step as f64 * self.dt;
        let partitioned = self.settings.partition.iter().any(|p| {
            t + 1e-9 >= p.at_s
                && t + 1e-9 < p.at_s + p.duration_s
                && (p.vehicles.contains(from) != p.vehicles.contains(to))
        });
        cut || partitioned
    }

    /// Advances the link's burst state to `step` and draws its loss there.
    fn burst_lost(&mut self, step: u64, from: &VehicleId, to: &VehicleId) -> bool {
        let Some(b) = self.settings.burst else {
            return false;
        };
        let every = u64::from(self.beacon_every);
        let key = (from.clone(), to.clone());
        let (mut at, mut bad) = match self.burst_state.get(&key) {
            Some(&s) => s,
            // The stationary distribution at the first beacon step, drawn at step 0.
            None => (
                0,
                self.draw(0, from, to, DRAW_BURST_STATE) < b.p_gb / (b.p_gb + b.p_bg),
            ),
        };
        while at < step {
            at += every;
            let u = self.draw(at, from, to, DRAW_BURST_STATE);
            bad = if bad { u >= b.p_bg } else { u < b.p_gb };
        }
        self.burst_state.insert(key, (at, bad));
        let loss = if bad { b.loss_bad } else { b.loss_good };
        self.draw(step, from, to, DRAW_BURST_LOSS) < loss
    }

    /// Whether `from`'s beacon of `step` reaches `to`, `distance` apart.
    fn delivers(&mut self, step: u64, from: &VehicleId, to: &VehicleId, distance: f64) -> bool {
        if distance > self.range {
            return false;
        }
        let mut up = !self.scheduled_down(step, from, to);
        // Every draw is made whatever the others say, so that no setting shifts
        // another's stream.
        if self.settings.loss > 0.0 && self.draw(step, from, to, DRAW_LOSS) < self.settings.loss {
            up = false;
        }
        if self.burst_lost(step, from, to) {
            up = false;
        }
        let c = self.counts.entry(to.clone()).or_default();
        if up {
            c.0 += 1;
        } else {
            c.1 += 1;
        }
        up
    }

    /// The rosters of `step`, from `(id, x)` of the live CAVs and each convoy's lead
    /// (for a cut of `lead` that starts now).
    pub fn rosters(
        &mut self,
        step: u64,
        live: &[(VehicleId, f64)],
        leads: &[VehicleId],
    ) -> Rosters {
        self.update_cuts(step, leads);
        if self.is_beacon_step(step) {
            let mut sent = BTreeMap::new();
            // Only the senders within range can be heard: each receiver looks at its
            // window of the road (every draw is keyed by its link, so which links are
            // looked at, and in what order, changes nothing else).
            let by_x = ByX::new(live.iter().map(|(id, x)| (*x, id)).collect());
            for (to, x_to) in live {
                let mut roster = Vec::new();
                let reach = self.range + WINDOW_SLACK;
                for (x_from, from) in by_x.window(x_to - reach, x_to + reach) {
                    if *from != to && self.delivers(step, from, to, (x_from - x_to).abs()) {
                        roster.push((*from).clone());
                    }
                }
                roster.sort();
                sent.insert(to.clone(), roster);
            }
            self.in_flight.push_back((step, sent));
        }
        let due = step.checked_sub(u64::from(self.settings.delay));
        match self.in_flight.front() {
            Some((s, _)) if Some(*s) == due => {
                let (s, decided) = self.in_flight.pop_front().unwrap_or_default();
                let here: BTreeSet<&VehicleId> = live.iter().map(|(id, _)| id).collect();
                Rosters {
                    by_receiver: decided
                        .into_iter()
                        .filter(|(to, _)| here.contains(to))
                        .collect(),
                    sent: Some(s),
                }
            }
            _ => Rosters::default(),
        }
    }

    /// Beacons delivered and dropped so far, per receiving CAV.
    pub fn counts(&self) -> Vec<BeaconCount> {
        self.counts
            .iter()
            .map(|(v, (delivered, dropped))| BeaconCount {
                vehicle: v.clone(),
                delivered: *delivered,
                dropped: *dropped,
                discarded: 0,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use convoy_scenario::channel::Burst;

    fn v(n: u32) -> VehicleId {
        VehicleId::cav(n)
    }

    fn line(n: u32, gap: f64) -> Vec<(VehicleId, f64)> {
        (1..=n).map(|i| (v(i), f64::from(i) * gap)).collect()
    }

    #[test]
    fn range_and_beacon_steps() {
        let live = vec![(v(1), 0.0), (v(2), 50.0), (v(3), 100.0)];
        let mut ch = RadioChannel::new(60.0, 4);
        let r = ch.rosters(0, &live, &[]);
        assert_eq!(r.sent, Some(0));
        assert_eq!(r.by_receiver[&v(1)], vec![v(2)]);
        assert_eq!(r.by_receiver[&v(2)], vec![v(1), v(3)]);
        assert_eq!(r.by_receiver[&v(3)], vec![v(2)]);
        assert_eq!(ch.rosters(1, &live, &[]), Rosters::default());
        assert_eq!(ch.rosters(8, &live, &[]).by_receiver[&v(2)].len(), 2);
    }

    fn delivered(ch: &mut RadioChannel, steps: u64, live: &[(VehicleId, f64)]) -> (u64, u64) {
        for s in 0..steps {
            ch.rosters(s, live, &[]);
        }
        ch.counts()
            .iter()
            .fold((0, 0), |(d, x), c| (d + c.delivered, x + c.dropped))
    }

    #[test]
    fn independent_loss_drops_its_share() {
        let settings = ChannelSettings {
            loss: 0.3,
            ..ChannelSettings::default()
        };
        let mut ch = RadioChannel::with_faults(60.0, 1, 0.025, 7, settings);
        let (d, x) = delivered(&mut ch, 2000, &line(4, 10.0));
        let share = x as f64 / (d + x) as f64;
        assert!((share - 0.3).abs() < 0.02, "lost {share}");
    }

    #[test]
    fn bursts_have_their_mean_loss_and_length() {
        // 20 % mean loss, bursts of 20 beacons (0.5 s at 25 ms).
        let settings = ChannelSettings {
            burst: Some(Burst {
                p_gb: 0.0125,
                p_bg: 0.05,
                loss_bad: 1.0,
                loss_good: 0.0,
            }),
            ..ChannelSettings::default()
        };
        let mut ch = RadioChannel::with_faults(60.0, 1, 0.025, 3, settings);
        let live = line(2, 10.0);
        let mut runs = Vec::new();
        let mut run = 0u64;
        let mut lost = 0u64;
        let steps = 40_000u64;
        for s in 0..steps {
            let heard = !ch.rosters(s, &live, &[]).by_receiver[&v(2)].is_empty();
            if heard {
                if run > 0 {
                    runs.push(run);
                }
                run = 0;
            } else {
                run += 1;
                lost += 1;
            }
        }
        let share = lost as f64 / steps as f64;
        let mean_run = runs.iter().sum::<u64>() as f64 / runs.len() as f64;
        assert!((share - 0.2).abs() < 0.03, "lost {share}");
        assert!((mean_run - 20.0).abs() < 3.0, "bursts of {mean_run}");
    }

    #[test]
    fn one_links_setting_does_not_reshuffle_another() {
        // veh2 → veh1 with loss; adding veh3 (new links) changes nothing for it.
        let settings = ChannelSettings {
            loss: 0.5,
            ..ChannelSettings::default()
        };
        let heard = |live: &[(VehicleId, f64)]| {
            let mut ch = RadioChannel::with_faults(60.0, 1, 0.025, 11, settings.clone());
            (0..200)
                .map(|s| ch.rosters(s, live, &[]).by_receiver[&v(1)].contains(&v(2)))
                .collect::<Vec<bool>>()
        };
        assert_eq!(heard(&line(2, 10.0)), heard(&line(3, 10.0)));
    }

    #[test]
    fn cuts_and_partitions_follow_their_schedule() {
        let settings = ChannelSettings {
            cut: vec![
                "lead@0.05+0.05".parse().unwrap(),
                "veh1-veh2@0.25+0.05".parse().unwrap(),
            ],
            partition: vec!["veh3@0.5+0.05".parse().unwrap()],
            ..ChannelSettings::default()
        };
        let mut ch = RadioChannel::with_faults(60.0, 1, 0.025, 1, settings);
        let live = line(3, 10.0);
        let lead = v(3);
        let at = |ch: &mut RadioChannel, s: u64| {
            ch.rosters(s, &live, std::slice::from_ref(&lead))
                .by_receiver
        };
        assert_eq!(at(&mut ch, 1)[&v(1)], vec![v(2), v(3)]);
        // The lead (veh3) is cut at steps 2 and 3.
        assert_eq!(at(&mut ch, 2)[&v(1)], vec![v(2)]);
        assert!(at(&mut ch, 3)[&v(3)].is_empty());
        assert_eq!(at(&mut ch, 4)[&v(3)], vec![v(1), v(2)]);
        // The pair veh1-veh2 at steps 10 and 11, both ways.
        let r = at(&mut ch, 10);
        assert_eq!(
            (r[&v(1)].clone(), r[&v(2)].clone()),
            (vec![v(3)], vec![v(3)])
        );
        assert_eq!(at(&mut ch, 12)[&v(1)], vec![v(2), v(3)]);
        // veh3 partitioned from the rest at steps 20 and 21.
        let r = at(&mut ch, 20);
        assert_eq!((r[&v(1)].clone(), r[&v(3)].clone()), (vec![v(2)], vec![]));
        assert_eq!(at(&mut ch, 22)[&v(3)], vec![v(1), v(2)]);
    }

    #[test]
    fn a_delay_delivers_later_the_beacons_of_their_step() {
        let settings = ChannelSettings {
            delay: 2,
            ..ChannelSettings::default()
        };
        let mut ch = RadioChannel::with_faults(60.0, 4, 0.025, 1, settings);
        let live = line(2, 10.0);
        assert_eq!(ch.rosters(0, &live, &[]), Rosters::default());
        assert_eq!(ch.rosters(1, &live, &[]), Rosters::default());
        let r = ch.rosters(2, &live, &[]);
        assert_eq!(r.sent, Some(0));
        assert_eq!(r.by_receiver[&v(1)], vec![v(2)]);
        for s in 3..6 {
            assert_eq!(ch.rosters(s, &live, &[]).sent, None, "step {s}");
        }
        assert_eq!(ch.rosters(6, &live, &[]).sent, Some(4));
    }
}
