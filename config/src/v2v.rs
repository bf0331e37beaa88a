//! The V2V settings an agent takes and `convoy run` hands on.

/// Where a beacon's state comes from (`--beacon-from`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum BeaconFrom {
    /// The pose, lane and speed this CAV was just commanded to (placed there by the
    /// bridge): beacon(k + 1) goes with command(k), and a step costs two message hops.
    #[default]
    Plan,
    /// SUMO's state in perception(k) (its reported speed and lane): beacon(k) goes
    /// after perception(k), and a step costs three hops.
    Sumo,
}

impl BeaconFrom {
    pub fn as_str(self) -> &'static str {
        match self {
            BeaconFrom::Plan => "plan",
            BeaconFrom::Sumo => "sumo",
        }
    }
}
