//! The client against fake peers on 127.0.0.1:0: exact request bytes, batching, error
//! statuses, truncated replies, closed sockets and silent peers.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::io::Write;
use std::net::{Ipv4Addr, TcpListener};
use std::sync::mpsc;
use std::thread::{self, JoinHandle};
use std::time::Instant;

use super::*;
use crate::traci::codec::read_message;

/// A peer thread running `script` on the accepted socket, and a client connected to it.
fn fake_peer(script: impl FnOnce(TcpStream) + Send + 'static) -> (Client, JoinHandle<()>) {
    let listener = TcpListener::bind((Ipv4Addr::LOCALHOST, 0)).unwrap();
    let addr = listener.local_addr().unwrap();
    let peer = thread::spawn(move || {
        let (stream, _) = listener.accept().unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        script(stream);
    });
    let client = Client::connect(addr, Duration::from_secs(5)).unwrap();
    (client, peer)
}

fn read_request(s: &mut TcpStream) -> Vec<u8> {
    let mut body = Vec::new();
    read_message(s, &mut body).unwrap();
    body
}

fn reply(s: &mut TcpStream, body: &[u8]) {
    let mut msg = ((body.len() + 4) as i32).to_be_bytes().to_vec();
    msg.extend_from_slice(body);
    s.write_all(&msg).unwrap();
}

fn ok_status(command: u8) -> Vec<u8> {
    vec![7, command, 0, 0, 0, 0, 0]
}

fn err_status(command: u8, text: &str) -> Vec<u8> {
    let mut out = vec![(7 + text.len()) as u8, command, 0xff];
    out.extend_from_slice(&(text.len() as i32).to_be_bytes());
    out.extend_from_slice(text.as_bytes());
    out
}

fn version_reply(api: i32) -> Vec<u8> {
    let mut body = ok_status(cmd::GET_VERSION);
    let mut w = Writer::new();
    w.command(cmd::GET_VERSION, |w| {
        w.i32(api).string("SUMO 1.28.0");
    });
    body.extend_from_slice(w.as_bytes());
    body
}

#[test]
fn get_version_sends_the_documented_bytes_and_parses_the_reply() {
    let (tx, rx) = mpsc::channel();
    let (mut client, peer) = fake_peer(move |mut s| {
        tx.send(read_request(&mut s)).unwrap();
        reply(&mut s, &version_reply(22));
        let _ = read_request(&mut s);
        reply(&mut s, &version_reply(19));
    });
    assert_eq!(
        client.get_version().unwrap(),
        (22, "SUMO 1.28.0".to_owned())
    );
    assert_eq!(rx.recv().unwrap(), vec![0x02, 0x00]);
    let err = client.get_version().unwrap_err();
    assert!(
        matches!(err, TraciError::Malformed(ref m) if m.contains("19")),
        "{err}"
    );
    peer.join().unwrap();
}

#[test]
fn step_with_puts_every_move_and_the_step_in_one_message() {
    let (tx, rx) = mpsc::channel();
    let (mut client, peer) = fake_peer(move |mut s| {
        tx.send(read_request(&mut s)).unwrap();
        let mut body = ok_status(vehicle::SET);
        body.extend(ok_status(vehicle::SET));
        body.extend(ok_status(cmd::SIM_STEP));
        body.extend_from_slice(&0i32.to_be_bytes());
        reply(&mut s, &body);
    });
    let moves = [
        MoveToXY::new("v0", 100.0, -4.8, 90.0),
        MoveToXY::new("v1", 50.0, 0.0, 90.0),
    ];
    assert!(client.step_with(&moves).unwrap().is_empty());
    let req = rx.recv().unwrap();
    let mut r = Reader::new(&req);
    let mut ids = Vec::new();
    while !r.is_empty() {
        let (id, mut c) = r.command().unwrap();
        if id == vehicle::SET {
            assert_eq!(c.u8().unwrap(), vehicle_var::MOVE_TO_XY);
            ids.push(c.string_owned().unwrap());
        } else {
            assert_eq!(id, cmd::SIM_STEP);
            assert_eq!(c.f64().unwrap(), 0.0);
            ids.push("step".to_owned());
        }
    }
    assert_eq!(ids, ["v0", "v1", "step"]);
    peer.join().unwrap();
}

#[test]
fn an_error_status_mid_batch_names_the_vehicle_and_the_client_stays_usable() {
    let (mut client, peer) = fake_peer(|mut s| {
        let _ = read_request(&mut s);
        let mut body = ok_status(vehicle::SET);
        body.extend(err_status(vehicle::SET, "Vehicle 'ghost' is not known."));
        body.extend_from_slice(&[0xde, 0xad, 0xbe, 0xef]); // junk after the error
        reply(&mut s, &body);
        let _ = read_request(&mut s);
        reply(&mut s, &version_reply(22));
    });
    let moves = [
        MoveToXY::new("v0", 1.0, 0.0, 90.0),
        MoveToXY::new("ghost", 1.0, 0.0, 90.0),
    ];
    match client.step_with(&moves) {
        Err(TraciError::Status {
            command,
            code,
            description,
            object,
        }) => {
            assert_eq!((command, code, object.as_str()), (0xc4, 0xff, "ghost"));
            assert!(description.contains("not known"));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(client.get_version().unwrap().0, 22);
    peer.join().unwrap();
}

#[test]
fn a_get_answered_for_another_variable_is_malformed() {
    let (mut client, peer) = fake_peer(|mut s| {
        let _ = read_request(&mut s);
        let mut body = ok_status(vehicle::GET);
        let mut w = Writer::new();
        w.command(vehicle::RESPONSE_GET, |w| {
            w.u8(vehicle_var::ANGLE).string("v0").typed_f64(90.0);
        });
        body.extend_from_slice(w.as_bytes());
        reply(&mut s, &body);
    });
    let err = client.vehicle_speed("v0").unwrap_err();
    assert!(matches!(err, TraciError::Malformed(_)), "{err}");
    peer.join().unwrap();
}

#[test]
fn a_truncated_reply_then_close_is_an_error_and_poisons_the_client() {
    let (mut client, peer) = fake_peer(|mut s| {
        let _ = read_request(&mut s);
        // Announces 32 bytes, sends 3, closes.
        s.write_all(&[0, 0, 0, 32, 7, 2, 0]).unwrap();
    });
    let err = client.simulation_step().unwrap_err();
    assert!(
        matches!(
            err,
            TraciError::Truncated {
                needed: 32,
                available: 7
            }
        ),
        "{err}"
    );
    peer.join().unwrap();
    assert!(matches!(client.time(), Err(TraciError::Unusable { .. })));
    assert!(client.close().is_ok());
}

#[test]
fn a_peer_that_closes_without_answering_gives_closed() {
    let (mut client, peer) = fake_peer(|mut s| {
        let _ = read_request(&mut s);
    });
    let err = client.simulation_step().unwrap_err();
    assert!(matches!(err, TraciError::Closed), "{err}");
    peer.join().unwrap();
}

#[test]
fn a_silent_peer_times_out_instead_of_hanging() {
    let (done_tx, done_rx) = mpsc::channel::<()>();
    let (mut client, peer) = fake_peer(move |mut s| {
        let _ = read_request(&mut s);
        let _ = done_rx.recv_timeout(Duration::from_secs(10));
    });
    client
        .set_timeouts(Duration::from_millis(200), Duration::from_millis(200))
        .unwrap();
    let t0 = Instant::now();
    let err = client.simulation_step().unwrap_err();
    let waited = t0.elapsed();
    assert!(matches!(err, TraciError::Timeout), "{err}");
    assert!(waited < Duration::from_secs(3), "waited {waited:?}");
    // A late reply must not be taken for the next call's answer.
    assert!(matches!(client.time(), Err(TraciError::Unusable { .. })));
    done_tx.send(()).unwrap();
    peer.join().unwrap();
}

#[test]
fn close_sends_0x7f_and_tolerates_a_peer_that_hangs_up() {
    let (tx, rx) = mpsc::channel();
    let (mut client, peer) = fake_peer(move |mut s| {
        tx.send(read_request(&mut s)).unwrap();
    });
    client.close().unwrap();
    assert_eq!(rx.recv().unwrap(), vec![0x02, 0x7f]);
    peer.join().unwrap();
    assert!(matches!(client.time(), Err(TraciError::Unusable { .. })));
}

#[test]
fn subscribe_sends_always_and_checks_the_immediate_block() {
    let (tx, rx) = mpsc::channel();
    let (mut client, peer) = fake_peer(move |mut s| {
        tx.send(read_request(&mut s)).unwrap();
        let mut body = ok_status(vehicle::SUBSCRIBE);
        let mut content = Writer::new();
        content
            .string("v0")
            .u8(1)
            .u8(vehicle_var::SPEED)
            .u8(0)
            .typed_f64(2.5);
        body.push(0);
        body.extend_from_slice(&((content.len() + 6) as i32).to_be_bytes());
        body.push(vehicle::RESPONSE_SUBSCRIBE);
        body.extend_from_slice(content.as_bytes());
        reply(&mut s, &body);
    });
    let block = client
        .subscribe_vehicle("v0", &[vehicle_var::SPEED])
        .unwrap();
    assert_eq!(block.get(vehicle_var::SPEED), Some(&Value::Double(2.5)));
    let req = rx.recv().unwrap();
    let mut r = Reader::new(&req);
    let (id, mut c) = r.command().unwrap();
    assert_eq!(id, vehicle::SUBSCRIBE);
    assert_eq!(c.f64().unwrap(), INVALID_DOUBLE);
    assert_eq!(c.f64().unwrap(), INVALID_DOUBLE);
    assert_eq!(c.string().unwrap(), "v0");
    assert_eq!((c.u8().unwrap(), c.u8().unwrap()), (1, vehicle_var::SPEED));
    assert!(c.is_empty());
    peer.join().unwrap();
}
