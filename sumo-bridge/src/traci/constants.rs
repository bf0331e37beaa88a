//! TraCI ids, from `shared/docs/TRACI.md` and `$SUMO_HOME/tools/traci/constants.py`
//! (SUMO 1.28, TraCI API 22). Variable ids are per domain: the same byte means different
//! things in the vehicle and simulation domains, hence the two modules.

/// Oldest TraCI API we accept (Debian's SUMO 1.15).
pub const MIN_API_VERSION: i32 = 20;
/// The API we were written against (SUMO 1.28); older ones get a warning.
pub const TESTED_API_VERSION: i32 = 22;

/// SUMO's "no value" double, also used for "always" in subscriptions.
pub const INVALID_DOUBLE: f64 = -1_073_741_824.0;
/// SUMO's "no value" integer.
pub const INVALID_INT: i32 = -1_073_741_824;

/// Control commands.
pub mod cmd {
    /// getVersion: reply carries API version and SUMO's version string.
    pub const GET_VERSION: u8 = 0x00;
    /// load: typed STRINGLIST of arguments.
    pub const LOAD: u8 = 0x01;
    /// simulationStep: raw f64 target time (0 = one step).
    pub const SIM_STEP: u8 = 0x02;
    /// setOrder: raw i32.
    pub const SET_ORDER: u8 = 0x03;
    /// Subscription filter, applied to the latest context subscription.
    pub const ADD_SUBSCRIPTION_FILTER: u8 = 0x7E;
    /// close: SUMO answers, then exits 0.
    pub const CLOSE: u8 = 0x7F;
}

/// Vehicle domain command ids.
pub mod vehicle {
    /// Get a vehicle variable.
    pub const GET: u8 = 0xA4;
    /// Response to [`GET`].
    pub const RESPONSE_GET: u8 = 0xB4;
    /// Set a vehicle variable.
    pub const SET: u8 = 0xC4;
    /// Variable subscription.
    pub const SUBSCRIBE: u8 = 0xD4;
    /// Variable subscription response.
    pub const RESPONSE_SUBSCRIBE: u8 = 0xE4;
    /// Context subscription.
    pub const SUBSCRIBE_CONTEXT: u8 = 0x84;
    /// Context subscription response.
    pub const RESPONSE_SUBSCRIBE_CONTEXT: u8 = 0x94;
}

/// Simulation domain command ids (object id "").
pub mod simulation {
    /// Get a simulation variable.
    pub const GET: u8 = 0xAB;
    /// Response to [`GET`].
    pub const RESPONSE_GET: u8 = 0xBB;
    /// Set a simulation variable.
    pub const SET: u8 = 0xCB;
    /// Variable subscription.
    pub const SUBSCRIBE: u8 = 0xDB;
    /// Variable subscription response.
    pub const RESPONSE_SUBSCRIBE: u8 = 0xEB;
    /// Context subscription.
    pub const SUBSCRIBE_CONTEXT: u8 = 0x8B;
    /// Context subscription response.
    pub const RESPONSE_SUBSCRIBE_CONTEXT: u8 = 0x9B;
}

/// Vehicle variable ids (get, set and subscribe).
pub mod vehicle_var {
    /// STRINGLIST of all vehicle ids in the network.
    pub const ID_LIST: u8 = 0x00;
    /// INTEGER number of vehicles.
    pub const ID_COUNT: u8 = 0x01;
    /// DOUBLE lateral speed, m/s.
    pub const SPEED_LAT: u8 = 0x32;
    /// DOUBLE speed, m/s (set: −1 hands control back).
    pub const SPEED: u8 = 0x40;
    /// DOUBLE maximum speed, m/s.
    pub const MAX_SPEED: u8 = 0x41;
    /// POSITION_2D of the front bumper.
    pub const POSITION: u8 = 0x42;
    /// DOUBLE angle in degrees, 0 = north, clockwise (eastbound = 90).
    pub const ANGLE: u8 = 0x43;
    /// DOUBLE length, m.
    pub const LENGTH: u8 = 0x44;
    /// COLOR.
    pub const COLOR: u8 = 0x45;
    /// DOUBLE maximum acceleration.
    pub const ACCEL: u8 = 0x46;
    /// DOUBLE maximum deceleration.
    pub const DECEL: u8 = 0x47;
    /// DOUBLE the driver's desired time headway tau, s (SUMO's `VAR_TAU`).
    pub const TAU: u8 = 0x48;
    /// DOUBLE minimum gap, m.
    pub const MIN_GAP: u8 = 0x4C;
    /// DOUBLE width, m.
    pub const WIDTH: u8 = 0x4D;
    /// STRING vehicle type id.
    pub const TYPE: u8 = 0x4F;
    /// STRING edge id.
    pub const ROAD_ID: u8 = 0x50;
    /// STRING lane id.
    pub const LANE_ID: u8 = 0x51;
    /// INTEGER lane index (0 = rightmost).
    pub const LANE_INDEX: u8 = 0x52;
    /// STRING route id.
    pub const ROUTE_ID: u8 = 0x53;
    /// DOUBLE position along the lane, m.
    pub const LANE_POSITION: u8 = 0x56;
    /// INTEGER signal bit set.
    pub const SIGNALS: u8 = 0x5B;
    /// DOUBLE acceleration, m/s².
    pub const ACCELERATION: u8 = 0x72;
    /// REMOVE (set): BYTE reason (3 = vaporized).
    pub const REMOVE: u8 = 0x81;
    /// ADD_FULL (set): COMPOUND of 12 STRINGs and 2 INTEGERs.
    pub const ADD_FULL: u8 = 0x85;
    /// INTEGER speed mode bit set.
    pub const SPEED_MODE: u8 = 0xB3;
    /// moveToXY (set): COMPOUND of 7.
    pub const MOVE_TO_XY: u8 = 0xB4;
    /// INTEGER lane change mode bit set.
    pub const LANE_CHANGE_MODE: u8 = 0xB6;
    /// DOUBLE lateral position on the lane, m.
    pub const LANE_POSITION_LAT: u8 = 0xB8;
}

/// Simulation variable ids.
pub mod sim_var {
    /// DOUBLE current time, s.
    pub const TIME: u8 = 0x66;
    /// STRINGLIST vehicles loaded this step.
    pub const LOADED_IDS: u8 = 0x72;
    /// STRINGLIST vehicles departed this step.
    pub const DEPARTED_IDS: u8 = 0x74;
    /// STRINGLIST vehicles arrived this step.
    pub const ARRIVED_IDS: u8 = 0x7A;
    /// DOUBLE step length, s.
    pub const DELTA_T: u8 = 0x7B;
    /// INTEGER vehicles in the network plus those still waiting to depart.
    pub const MIN_EXPECTED: u8 = 0x7D;
    /// STRINGLIST vehicles in a collision this step.
    pub const COLLIDING_IDS: u8 = 0x81;
}

/// Value type ids.
pub mod types {
    /// f64 x, f64 y.
    pub const POSITION_2D: u8 = 0x01;
    /// f64 x, y, z.
    pub const POSITION_3D: u8 = 0x03;
    /// u8.
    pub const UBYTE: u8 = 0x07;
    /// i8.
    pub const BYTE: u8 = 0x08;
    /// i32.
    pub const INTEGER: u8 = 0x09;
    /// f64.
    pub const DOUBLE: u8 = 0x0B;
    /// i32 n + n bytes UTF-8.
    pub const STRING: u8 = 0x0C;
    /// i32 n + n strings.
    pub const STRINGLIST: u8 = 0x0E;
    /// i32 count, then typed items.
    pub const COMPOUND: u8 = 0x0F;
    /// i32 n + n f64.
    pub const DOUBLELIST: u8 = 0x10;
    /// u8 r, g, b, a.
    pub const COLOR: u8 = 0x11;
}

/// Status result codes.
pub mod status {
    /// Success.
    pub const OK: u8 = 0x00;
    /// The command is not implemented.
    pub const NOT_IMPLEMENTED: u8 = 0x01;
    /// The command failed.
    pub const ERR: u8 = 0xFF;
}

/// Context subscription filter types (command [`cmd::ADD_SUBSCRIPTION_FILTER`]).
pub mod filter {
    /// BYTE list of lane offsets.
    pub const LANES: u8 = 0x01;
    /// No opposite-direction lanes.
    pub const NO_OPPOSITE: u8 = 0x02;
    /// DOUBLE downstream distance.
    pub const DOWNSTREAM_DIST: u8 = 0x03;
    /// DOUBLE upstream distance.
    pub const UPSTREAM_DIST: u8 = 0x04;
    /// Leader and follower on each lane.
    pub const LEAD_FOLLOW: u8 = 0x05;
    /// DOUBLE lateral distance.
    pub const LATERAL_DIST: u8 = 0x0B;
}

/// True for a variable-subscription response id (0xE0-0xEF, and SUMO's later 0x64-0x6B).
pub fn is_variable_response(id: u8) -> bool {
    matches!(id, 0xE0..=0xEF | 0x64..=0x6B)
}

/// True for a context-subscription response id (0x90-0x9F, and SUMO's later 0x14-0x1B).
pub fn is_context_response(id: u8) -> bool {
    matches!(id, 0x90..=0x9F | 0x14..=0x1B)
}
