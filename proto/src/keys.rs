//! Every Zenoh key expression of convoy, one function each. No key is formatted
//! anywhere else. All keys live under `convoy/<run>/`, so runs never see each other.

use crate::ids::{RunId, VehicleId};

/// [`crate::Perception`] for one CAV; published by the bridge.
pub fn perception(run: &RunId, vehicle: &VehicleId) -> String {
    format!("convoy/{run}/perception/{vehicle}")
}

/// The road cell of a position: V2V keys are partitioned by `cell_m` metres of road
/// (the V2V range), so that a CAV subscribes only to the cells a sender in range can
/// be in.
pub fn cell_of(x: f64, cell_m: f64) -> i64 {
    let c = (x / cell_m.max(1.0)).floor();
    if c.is_finite() {
        c.clamp(-1e12, 1e12) as i64
    } else {
        0
    }
}

/// [`crate::V2v`] (hello, then beacons) of one CAV in road cell `cell`; published by
/// that CAV's agent. The sender's id is the last chunk, so that per-vehicle permissions
/// stay expressible.
pub fn beacon(run: &RunId, cell: i64, vehicle: &VehicleId) -> String {
    format!("convoy/{run}/v2v/c{cell}/{vehicle}")
}

/// Every CAV's [`crate::V2v`] in road cell `cell`; subscribed to by the agents near it.
pub fn beacons_in(run: &RunId, cell: i64) -> String {
    format!("convoy/{run}/v2v/c{cell}/*")
}

/// [`crate::Command`] of one CAV; published by that CAV's agent.
pub fn command(run: &RunId, vehicle: &VehicleId) -> String {
    format!("convoy/{run}/command/{vehicle}")
}

/// Every CAV's [`crate::Command`]; subscribed to by the bridge.
pub fn commands(run: &RunId) -> String {
    format!("convoy/{run}/command/*")
}

/// [`crate::Ready`] of one agent before the first step; published by that agent.
pub fn ready(run: &RunId, vehicle: &VehicleId) -> String {
    format!("convoy/{run}/ready/{vehicle}")
}

/// Every agent's [`crate::Ready`]; subscribed to by the bridge.
pub fn readies(run: &RunId) -> String {
    format!("convoy/{run}/ready/*")
}

/// Queryable answering [`crate::Fleet`]; declared by the bridge.
pub fn fleet(run: &RunId) -> String {
    format!("convoy/{run}/fleet")
}

/// Queryable answering [`crate::Claim`] with [`crate::ClaimReply`]: a replica's claim of
/// a free CAV id; declared by the bridge.
pub fn claim(run: &RunId) -> String {
    format!("convoy/{run}/claim")
}

/// [`crate::StepReport`]s; published by the bridge, read by the coordinator.
pub fn report(run: &RunId) -> String {
    format!("convoy/{run}/report")
}

/// [`crate::Control`]; published by the coordinator, read by every process.
pub fn control(run: &RunId) -> String {
    format!("convoy/{run}/control")
}

/// Liveliness token of one CAV's agent.
pub fn agent_alive(run: &RunId, vehicle: &VehicleId) -> String {
    format!("convoy/{run}/alive/agent/{vehicle}")
}

/// Liveliness tokens of every agent (for liveliness subscribers and queries).
pub fn agents_alive(run: &RunId) -> String {
    format!("convoy/{run}/alive/agent/*")
}

/// Liveliness token of the bridge.
pub fn bridge_alive(run: &RunId) -> String {
    format!("convoy/{run}/alive/bridge")
}

/// Liveliness token of the coordinator; processes exit when it is gone.
pub fn coordinator_alive(run: &RunId) -> String {
    format!("convoy/{run}/alive/coordinator")
}

/// Queryable answering [`crate::RetrieveRequest`] with [`crate::Retrieved`]; declared by
/// the memory service.
pub fn memory_retrieve(run: &RunId) -> String {
    format!("convoy/{run}/memory/retrieve")
}

/// Queryable answering [`crate::AddRequest`] with [`crate::AddReply`]; declared by the
/// memory service.
pub fn memory_add(run: &RunId) -> String {
    format!("convoy/{run}/memory/add")
}

/// Queryable answering [`crate::MemoryCounts`]; declared by the memory service.
pub fn memory_count(run: &RunId) -> String {
    format!("convoy/{run}/memory/count")
}

/// Liveliness token of the memory service.
pub fn memory_alive(run: &RunId) -> String {
    format!("convoy/{run}/alive/memory")
}

/// Every key of run `run` (for access control: what a router may forward).
pub fn everything(run: &RunId) -> String {
    format!("convoy/{run}/**")
}

/// One CAV's [`crate::V2v`] in every road cell (for access control: what it may put).
pub fn beacons_of(run: &RunId, vehicle: &VehicleId) -> String {
    format!("convoy/{run}/v2v/*/{vehicle}")
}

/// Every CAV's [`crate::V2v`] in every road cell (for access control: what a CAV may
/// hear).
pub fn all_beacons(run: &RunId) -> String {
    format!("convoy/{run}/v2v/**")
}

/// Every CAV's [`crate::Perception`] (for access control: what the bridge may put).
pub fn perceptions(run: &RunId) -> String {
    format!("convoy/{run}/perception/*")
}

/// Every liveliness token of the run (the agents', the bridge's, the coordinator's, the
/// memory's).
pub fn all_alive(run: &RunId) -> String {
    format!("convoy/{run}/alive/**")
}

/// The vehicle id at the end of a per-vehicle key (`convoy/r/command/veh3` → `veh3`).
pub fn vehicle_of(key: &str) -> Option<VehicleId> {
    key.rsplit('/').next()?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_their_vehicle() {
        let run: RunId = "r1".parse().unwrap();
        let veh = VehicleId::cav(3);
        assert_eq!(command(&run, &veh), "convoy/r1/command/veh3");
        assert_eq!(vehicle_of(&command(&run, &veh)), Some(veh.clone()));
        assert_eq!(vehicle_of(&agent_alive(&run, &veh)), Some(veh));
        assert_eq!(vehicle_of("convoy/r1/command/bad*"), None);
        assert_eq!(
            beacon(&run, -1, &VehicleId::cav(2)),
            "convoy/r1/v2v/c-1/veh2"
        );
        assert_eq!(
            vehicle_of(&beacon(&run, 7, &VehicleId::cav(2))),
            Some(VehicleId::cav(2))
        );
        assert_eq!(
            (
                cell_of(59.9, 60.0),
                cell_of(60.0, 60.0),
                cell_of(-0.1, 60.0)
            ),
            (0, 1, -1)
        );
        assert_eq!(cell_of(f64::NAN, 60.0), 0);
    }
}
