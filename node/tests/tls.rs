//! Mutual TLS on real Zenoh sessions over loopback: a listener with its run's identity
//! admits a client with a certificate of the same run's CA, and no other — not a plain
//! TCP client, not a TLS client without a certificate, not one whose certificate another
//! CA signed (another run's).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use convoy_node::bus::{self, BusConfig};
use convoy_node::pki::{self, Identity, RunCa};
use std::time::Duration;
use zenoh::Wait;

/// A client session of `config` that gives up after 1.5 s.
fn client(mut config: BusConfig, endpoint: &str) -> zenoh::Result<zenoh::Session> {
    config.mode = Some("client".to_owned());
    config.connect = vec![endpoint.to_owned()];
    let mut z = config.zenoh().unwrap();
    z.insert_json5("connect/timeout_ms", "1500").unwrap();
    zenoh::open(z).wait()
}

#[test]
fn only_a_certificate_of_the_runs_ca_opens_a_link() {
    let ca = RunCa::create(&pki::run_dir("tls-test-a"), "tls-test-a").unwrap();
    let other = RunCa::create(&pki::run_dir("tls-test-b"), "tls-test-b").unwrap();
    let (listener_id, good) = (ca.issue("bridge").unwrap(), ca.issue("veh1").unwrap());
    let stranger = other.issue("veh1").unwrap();
    let port = bus::free_port().unwrap();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let listener = BusConfig {
        mode: Some("peer".to_owned()),
        listen: vec![endpoint.clone()],
        tls: Some(listener_id.clone()),
        ..BusConfig::default()
    }
    .open()
    .unwrap();
    let heard = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let h = heard.clone();
    let _sub = listener
        .declare_subscriber("convoy/tls-test/**")
        .callback(move |_| {
            h.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        })
        .wait()
        .unwrap();

    // Plain TCP to the TLS port: no link.
    let plain = client(BusConfig::default(), &format!("tcp/127.0.0.1:{port}"));
    assert!(plain.is_err(), "a plain TCP client opened a link");
    // TLS trusting the run's CA, but without a certificate of its own.
    let mut z = BusConfig {
        mode: Some("client".to_owned()),
        connect: vec![endpoint.clone()],
        ..BusConfig::default()
    }
    .zenoh()
    .unwrap();
    z.insert_json5(
        "transport/link/tls/root_ca_certificate",
        &serde_json::Value::String(listener_id.ca.display().to_string()).to_string(),
    )
    .unwrap();
    z.insert_json5("connect/timeout_ms", "1500").unwrap();
    assert!(
        zenoh::open(z).wait().is_err(),
        "a TLS client without a certificate opened a link"
    );
    // Another run's certificate, trusting its own CA.
    let foreign = client(
        BusConfig {
            tls: Some(stranger.clone()),
            ..BusConfig::default()
        },
        &endpoint,
    );
    assert!(foreign.is_err(), "another CA's certificate opened a link");
    // Another run's certificate and key, trusting this run's CA: the listener refuses it.
    let mixed = Identity {
        ca: listener_id.ca.clone(),
        ..stranger
    };
    let forged = client(
        BusConfig {
            tls: Some(mixed),
            ..BusConfig::default()
        },
        &endpoint,
    );
    assert!(forged.is_err(), "a certificate of another CA opened a link");

    // The run's own certificate: a link, and its put arrives.
    let ok = client(
        BusConfig {
            tls: Some(good),
            ..BusConfig::default()
        },
        &endpoint,
    )
    .expect("the run's certificate opens a link");
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while heard.load(std::sync::atomic::Ordering::SeqCst) == 0 {
        assert!(
            std::time::Instant::now() < deadline,
            "the put did not arrive"
        );
        ok.put("convoy/tls-test/x", vec![1u8]).wait().unwrap();
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_missing_certificate_file_is_a_clear_error() {
    let dir = pki::run_dir("tls-test-missing");
    let ca = RunCa::create(&dir, "tls-test-missing").unwrap();
    ca.issue("bridge").unwrap();
    let err = bus::identity(&dir, "veh9").unwrap_err().to_string();
    assert!(err.contains("veh9.pem"), "{err}");
    assert!(bus::identity(&dir, "bridge").is_ok());
}
