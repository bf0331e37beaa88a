//! Who may do what on a secure run's bus: Zenoh's access control, generated per run.
//!
//! Zenoh matches a link's subject by the common name of the certificate its other end
//! showed (`cert_common_names`; [`crate::pki`] puts the process's name there), and has
//! no templates, so the policy names every vehicle of the run: one subject, one set of
//! rules on its own keys and one policy each, beside the bridge's, the coordinator's,
//! the memory service's and the router's. Every rule is an **ingress** rule: a node
//! checks what arrives over a link against the sender at the other end of that link.
//! Every process of a run loads the same policy, so in a mesh of peers (where peers
//! do not forward each other's messages) every receiver checks every sender itself;
//! with a router, the router checks its clients and the peers behind it trust what the
//! router forwards (the `router` subject may do anything under the run's keys). What
//! a node sends is not restricted (egress is allowed to everyone): a subscriber gets
//! only what it could declare. Everything else is denied, the run's other keys and
//! Zenoh's admin space included.
//!
//! What each role may do (its ingress rules; "hear" is declaring a subscriber):
//! - a vehicle `vehN`: put its own beacons (`v2v/*/vehN`), command and ready message;
//!   hold its own liveliness token; hear its own perception, every beacon and
//!   `control`; query `fleet` and the memory's retrieval;
//! - the bridge: put perceptions and step reports; declare and answer `fleet` and
//!   `claim`; hear commands, ready messages and `control`; hold its token;
//! - the coordinator: put `control`; query the memory (adds, counts, retrievals) and
//!   `fleet`; hear the step reports; hold its token;
//! - the memory service: declare and answer its three queryables; hold its token;
//! - a fleet's observer (`convoy fleet up` on the host): hear the step reports, query
//!   `fleet`;
//! - a fleet's enrolment certificate ([`ENROL`]): query `claim`, and nothing else;
//! - every subject but the enrolment's: watch and query the run's liveliness tokens.

use convoy_proto::{keys, RunId, VehicleId};
use serde_json::{json, Value};

/// The policy's file in a run's certificate folder (not secret: it names keys and
/// common names only).
pub const FILE: &str = "acl.json";

const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

/// The common name of a fleet's enrolment certificate: every agent replica starts
/// with it, and it may only claim a vehicle (the answer carries that vehicle's
/// certificate).
pub const ENROL: &str = "enrol";

/// The common name of the certificate `convoy fleet up` follows its fleet with.
pub const OBSERVER: &str = "observer";

/// The run's access control (Zenoh's `access_control` section) for the vehicles
/// `vehicles`, the bridge, the coordinator, the memory service and a router.
pub fn policy(run: &RunId, vehicles: &[VehicleId]) -> Value {
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    let mut rule = |id: &str, messages: &[&str], key_exprs: Vec<String>| {
        rules.push(json!({
            "id": id,
            "messages": messages,
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": key_exprs,
        }));
        id.to_owned()
    };
    let alive = rule(
        "anyone-watches-liveliness",
        &["declare_liveliness_subscriber", "liveliness_query"],
        vec![keys::all_alive(run)],
    );
    let hears = rule(
        "vehicle-hears",
        &["declare_subscriber"],
        vec![keys::all_beacons(run), keys::control(run)],
    );
    // Not `claim`: a vehicle has its id; a fleet replica claims before it is one, with
    // the enrolment certificate ([`ENROL`]).
    let asks = rule(
        "vehicle-asks",
        &["query"],
        vec![keys::fleet(run), keys::memory_retrieve(run)],
    );
    let mut roles: Vec<(String, Vec<String>)> = Vec::new();
    for v in vehicles {
        let own = rule(
            &format!("{v}-puts"),
            &["put"],
            vec![
                keys::beacons_of(run, v),
                keys::command(run, v),
                keys::ready(run, v),
            ],
        );
        let token = rule(
            &format!("{v}-token"),
            &["liveliness_token"],
            vec![keys::agent_alive(run, v)],
        );
        let perception = rule(
            &format!("{v}-hears-its-perception"),
            &["declare_subscriber"],
            vec![keys::perception(run, v)],
        );
        roles.push((
            v.to_string(),
            vec![own, token, perception, hears.clone(), asks.clone()],
        ));
    }
    let bridge = vec![
        rule(
            "bridge-puts",
            &["put"],
            vec![keys::perceptions(run), keys::report(run)],
        ),
        rule(
            "bridge-answers",
            &["declare_queryable", "reply"],
            vec![keys::fleet(run), keys::claim(run)],
        ),
        rule(
            "bridge-hears",
            &["declare_subscriber"],
            vec![keys::commands(run), keys::readies(run), keys::control(run)],
        ),
        rule(
            "bridge-token",
            &["liveliness_token"],
            vec![keys::bridge_alive(run)],
        ),
    ];
    roles.push(("bridge".to_owned(), bridge));
    let coordinator = vec![
        rule("coordinator-puts", &["put"], vec![keys::control(run)]),
        rule(
            "coordinator-asks",
            &["query"],
            vec![
                keys::memory_add(run),
                keys::memory_count(run),
                keys::memory_retrieve(run),
                keys::fleet(run),
            ],
        ),
        rule(
            "coordinator-hears",
            &["declare_subscriber"],
            vec![keys::report(run)],
        ),
        rule(
            "coordinator-token",
            &["liveliness_token"],
            vec![keys::coordinator_alive(run)],
        ),
    ];
    roles.push(("coordinator".to_owned(), coordinator));
    let memory = vec![
        rule(
            "memory-answers",
            &["declare_queryable", "reply"],
            vec![
                keys::memory_retrieve(run),
                keys::memory_add(run),
                keys::memory_count(run),
            ],
        ),
        rule(
            "memory-token",
            &["liveliness_token"],
            vec![keys::memory_alive(run)],
        ),
    ];
    roles.push(("memory".to_owned(), memory));
    // Watching a fleet from its host (`convoy fleet up`): the reports and the claims.
    roles.push((
        OBSERVER.to_owned(),
        vec![
            rule(
                "observer-hears",
                &["declare_subscriber"],
                vec![keys::report(run)],
            ),
            rule("observer-asks", &["query"], vec![keys::fleet(run)]),
            alive.clone(),
        ],
    ));
    // A fleet replica before it has a vehicle: it may ask for one, nothing else.
    roles.push((
        ENROL.to_owned(),
        vec![rule("enrol-claims", &["query"], vec![keys::claim(run)])],
    ));
    roles.push((
        "router".to_owned(),
        vec![rule(
            "router-forwards",
            &ALL_MESSAGES,
            vec![keys::everything(run)],
        )],
    ));
    rules.push(json!({
        "id": "anyone-receives",
        "messages": ALL_MESSAGES,
        "flows": ["egress"],
        "permission": "allow",
        "key_exprs": [keys::everything(run)],
    }));
    for (name, mut granted) in roles {
        if name != ENROL && !granted.contains(&alive) {
            granted.push(alive.clone());
        }
        granted.push("anyone-receives".to_owned());
        subjects.push(json!({ "id": name, "cert_common_names": [name] }));
        policies.push(json!({ "id": name, "rules": granted, "subjects": [name] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_vehicle_has_its_own_subject_rules_and_policy_and_zenoh_takes_it() {
        let run: RunId = "r1".parse().unwrap_or_else(|_| unreachable!());
        let vehicles = [VehicleId::cav(1), VehicleId::cav(2)];
        let p = policy(&run, &vehicles);
        let ids = |k: &str| -> Vec<String> {
            p[k].as_array()
                .into_iter()
                .flatten()
                .filter_map(|r| r["id"].as_str().map(str::to_owned))
                .collect()
        };
        for name in [
            "veh1",
            "veh2",
            "bridge",
            "coordinator",
            "memory",
            "router",
            ENROL,
            OBSERVER,
        ] {
            assert!(ids("subjects").contains(&name.to_owned()), "{name}");
            assert!(ids("policies").contains(&name.to_owned()), "{name}");
        }
        let rule = |id: &str| {
            p["rules"]
                .as_array()
                .into_iter()
                .flatten()
                .find(|r| r["id"] == id)
                .cloned()
                .unwrap_or_default()
        };
        // veh2 may put its own command and beacons, never veh1's.
        let puts = rule("veh2-puts").to_string();
        assert!(puts.contains("convoy/r1/command/veh2"), "{puts}");
        assert!(puts.contains("convoy/r1/v2v/*/veh2"), "{puts}");
        assert!(!puts.contains("veh1"), "{puts}");
        // The rules that allow `message` on a key expression containing `key`.
        let allowing = |message: &str, key: &str| -> Vec<Value> {
            p["rules"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|r| {
                    r["messages"]
                        .to_string()
                        .contains(&format!("\"{message}\""))
                        && r["key_exprs"].to_string().contains(key)
                })
                .map(|r| r["id"].clone())
                .collect()
        };
        // Only the coordinator puts control; only the enrolment certificate claims.
        assert_eq!(
            allowing("put", "convoy/r1/control"),
            vec![json!("coordinator-puts")]
        );
        assert_eq!(
            allowing("query", "convoy/r1/claim"),
            vec![json!("enrol-claims")]
        );
        // The enrolment certificate may ask for a vehicle and receive the answer only.
        let enrol = p["policies"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|p| p["id"] == ENROL)
            .map(|p| p["rules"].clone());
        assert_eq!(enrol, Some(json!(["enrol-claims", "anyone-receives"])));
        assert_eq!(
            rule("enrol-claims")["key_exprs"],
            json!(["convoy/r1/claim"])
        );
        // Zenoh takes it as its access_control section, and a session opens with it
        // (where Zenoh checks the rules, subjects and policies against each other).
        let mut config = zenoh::Config::default();
        for (key, value) in [
            ("access_control", p.to_string()),
            ("scouting/multicast/enabled", "false".to_owned()),
            ("listen/endpoints", "[]".to_owned()),
        ] {
            config
                .insert_json5(key, &value)
                .unwrap_or_else(|e| panic!("zenoh refused {key}: {e}"));
        }
        use zenoh::Wait;
        let session = zenoh::open(config)
            .wait()
            .unwrap_or_else(|e| panic!("no session with the policy: {e}"));
        let _ = session.close().wait();
    }
}
