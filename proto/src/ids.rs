//! Validated identifiers. They become parts of Zenoh key expressions, so they are
//! restricted to `[A-Za-z0-9_-]`, 1 to 32 characters.

use serde::{Deserialize, Deserializer, Serialize};
use std::{cmp::Ordering, fmt, str::FromStr};

/// Why a string is not a valid id.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("invalid {kind} {value:?}: use 1 to 32 characters from A-Z a-z 0-9 _ -")]
pub struct IdError {
    kind: &'static str,
    value: String,
}

fn validate(kind: &'static str, s: &str) -> Result<(), IdError> {
    let ok = !s.is_empty()
        && s.len() <= 32
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(IdError {
            kind,
            value: s.chars().take(64).collect(),
        })
    }
}

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident, $kind:literal) => {
        $(#[$doc])*
        #[derive(Clone, PartialEq, Eq, Hash, Serialize)]
        pub struct $name(String);

        impl $name {
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl FromStr for $name {
            type Err = IdError;
            fn from_str(s: &str) -> Result<Self, IdError> {
                validate($kind, s)?;
                Ok(Self(s.to_owned()))
            }
        }

        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let s = String::deserialize(d)?;
                s.parse().map_err(serde::de::Error::custom)
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl fmt::Debug for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "{}", self.0)
            }
        }
    };
}

id_type!(
    /// A vehicle's id, as SUMO knows it (`veh3`). Orders naturally: `veh2 < veh10`.
    VehicleId,
    "vehicle id"
);
id_type!(
    /// One run of the system: it scopes every key expression, so runs never mix.
    RunId,
    "run id"
);

impl RunId {
    /// The run id `convoy`, for a single hand-started fleet.
    pub fn default_run() -> Self {
        Self("convoy".to_owned())
    }
}

impl VehicleId {
    /// The CAV `veh{n}`.
    pub fn cav(n: u32) -> Self {
        Self(format!("veh{n}"))
    }

    /// `n` of a CAV `veh{n}`; `None` for any other id.
    pub fn cav_number(&self) -> Option<u32> {
        let n = self.0.strip_prefix("veh")?;
        if n.starts_with('0') {
            return None;
        }
        n.parse().ok()
    }

    /// Splits `veh10` into `("veh", Some(10))` for natural ordering.
    fn natural_key(&self) -> (&str, Option<u64>) {
        let digits = self.0.bytes().rev().take_while(u8::is_ascii_digit).count();
        let (prefix, num) = self.0.split_at(self.0.len() - digits);
        (prefix, num.parse().ok())
    }
}

impl Ord for VehicleId {
    fn cmp(&self, other: &Self) -> Ordering {
        self.natural_key()
            .cmp(&other.natural_key())
            .then_with(|| self.0.cmp(&other.0))
    }
}

impl PartialOrd for VehicleId {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validates() {
        assert!("veh3".parse::<VehicleId>().is_ok());
        assert!("a/b".parse::<VehicleId>().is_err());
        assert!("".parse::<VehicleId>().is_err());
        assert!("x*".parse::<RunId>().is_err());
        assert!("a".repeat(33).parse::<RunId>().is_err());
        let err = serde_json::from_str::<VehicleId>("\"veh$\"").unwrap_err();
        assert!(err.to_string().contains("invalid vehicle id"));
    }

    #[test]
    fn orders_naturally() {
        let mut ids: Vec<VehicleId> = ["veh10", "veh2", "veh1", "env3", "veh"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        ids.sort();
        let names: Vec<&str> = ids.iter().map(VehicleId::as_str).collect();
        assert_eq!(names, ["env3", "veh", "veh1", "veh2", "veh10"]);
    }
}
