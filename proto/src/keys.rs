//! Every Zenoh key expression of convoy, one function each. No key is formatted
//! anywhere else. All keys live under `convoy/<run>/`, so runs never see each other.

use crate::ids::{RunId, VehicleId};

/// [`crate::Perception`] for one CAV; published by the bridge.
pub fn perception(run: &RunId, vehicle: &VehicleId) -> String {
    format!("convoy/{run}/perception/{vehicle}")
}

/// [`crate::V2v`] (hello, then beacons) of one CAV; published by that CAV's agent.
pub fn beacon(run: &RunId, vehicle: &VehicleId) -> String {
    format!("convoy/{run}/v2v/{vehicle}")
}

/// Every CAV's [`crate::V2v`]; subscribed to by agents.
pub fn beacons(run: &RunId) -> String {
    format!("convoy/{run}/v2v/*")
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
    }
}
