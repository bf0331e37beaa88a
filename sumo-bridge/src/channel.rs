//! The radio channel: which V2V links exist at a step. The bridge asks it for every
//! CAV's roster (whose beacon the CAV will receive) and tells the agents; it never
//! relays beacons itself. Today a link exists when both ends are live and within
//! communication range (longitudinal distance, as the reference measures it); loss,
//! delay and cuts are further [`LinkModel`]s composed here, seeded, without touching
//! the loop.

use convoy_proto::VehicleId;
use std::collections::BTreeMap;

/// Decides whether `from`'s beacon of `step` reaches `to`.
pub trait LinkModel: Send + std::fmt::Debug {
    fn delivers(&mut self, step: u64, from: &VehicleId, to: &VehicleId, distance: f64) -> bool;
}

/// Links within a fixed range.
#[derive(Debug, Clone)]
pub struct Range(pub f64);

impl LinkModel for Range {
    fn delivers(&mut self, _: u64, _: &VehicleId, _: &VehicleId, distance: f64) -> bool {
        distance <= self.0
    }
}

/// The channel: every model must let a beacon through for the link to exist.
#[derive(Debug)]
pub struct RadioChannel {
    models: Vec<Box<dyn LinkModel>>,
    beacon_every: u32,
}

impl RadioChannel {
    /// Range only, beacons every `beacon_every` steps.
    pub fn new(range: f64, beacon_every: u32) -> Self {
        Self {
            models: vec![Box::new(Range(range))],
            beacon_every: beacon_every.max(1),
        }
    }

    /// Adds a further model (loss, cuts, ...).
    pub fn with(mut self, model: Box<dyn LinkModel>) -> Self {
        self.models.push(model);
        self
    }

    pub fn is_beacon_step(&self, step: u64) -> bool {
        step.is_multiple_of(u64::from(self.beacon_every))
    }

    /// The roster of every live CAV at `step`, from `(id, x)` of the live CAVs, each
    /// roster in id order. Empty rosters on steps without beacons.
    pub fn rosters(
        &mut self,
        step: u64,
        live: &[(VehicleId, f64)],
    ) -> BTreeMap<VehicleId, Vec<VehicleId>> {
        let beacon = self.is_beacon_step(step);
        let mut out = BTreeMap::new();
        for (to, x_to) in live {
            let mut roster = Vec::new();
            if beacon {
                for (from, x_from) in live {
                    if from == to {
                        continue;
                    }
                    let d = (x_from - x_to).abs();
                    if self
                        .models
                        .iter_mut()
                        .all(|m| m.delivers(step, from, to, d))
                    {
                        roster.push(from.clone());
                    }
                }
                roster.sort();
            }
            out.insert(to.clone(), roster);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_and_beacon_steps() {
        let v = |n| VehicleId::cav(n);
        let live = vec![(v(1), 0.0), (v(2), 50.0), (v(3), 100.0)];
        let mut ch = RadioChannel::new(60.0, 4);
        let r = ch.rosters(0, &live);
        assert_eq!(r[&v(1)], vec![v(2)]);
        assert_eq!(r[&v(2)], vec![v(1), v(3)]);
        assert_eq!(r[&v(3)], vec![v(2)]);
        assert!(ch.rosters(1, &live).values().all(Vec::is_empty));
        assert_eq!(ch.rosters(8, &live)[&v(2)].len(), 2);
    }

    #[derive(Debug)]
    struct Cut;
    impl LinkModel for Cut {
        fn delivers(&mut self, _: u64, from: &VehicleId, _: &VehicleId, _: f64) -> bool {
            from.as_str() != "veh1"
        }
    }

    #[test]
    fn further_models_compose() {
        let v = |n| VehicleId::cav(n);
        let live = vec![(v(1), 0.0), (v(2), 10.0)];
        let mut ch = RadioChannel::new(60.0, 1).with(Box::new(Cut));
        let r = ch.rosters(0, &live);
        assert!(r[&v(2)].is_empty());
        assert_eq!(r[&v(1)], vec![v(2)]);
    }
}
