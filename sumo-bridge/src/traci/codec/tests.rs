//! Byte fixtures (the hex examples of TRACI.md) and hostile input for the codec.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::io::Cursor;

use super::*;
use crate::traci::client::MoveToXY;
use crate::traci::constants::{cmd, vehicle, vehicle_var};
use crate::traci::subscription::{parse_step_results, SubscriptionResult};

fn hex(s: &str) -> Vec<u8> {
    let s: String = s.chars().filter(|c| !c.is_whitespace()).collect();
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

/// Prepend the 4-byte length to a message body.
fn framed(body: &[u8]) -> Vec<u8> {
    let mut out = ((body.len() + 4) as i32).to_be_bytes().to_vec();
    out.extend_from_slice(body);
    out
}

/// A block with the extended header, as SUMO writes subscription responses.
fn ext_block(id: u8, content: &[u8]) -> Vec<u8> {
    let mut out = vec![0];
    out.extend_from_slice(&((content.len() + 6) as i32).to_be_bytes());
    out.push(id);
    out.extend_from_slice(content);
    out
}

/// Tiny deterministic PRNG (xorshift64*), so the fuzz tests need no crate.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

#[test]
fn get_version_request_matches_traci_md() {
    let msg = encode_message([(cmd::GET_VERSION, &[][..])]).unwrap();
    assert_eq!(msg, hex("00000006 02 00"));
}

#[test]
fn position_request_matches_traci_md() {
    let mut w = Writer::new();
    let start = w.begin_message();
    w.command(vehicle::GET, |w| {
        w.u8(vehicle_var::POSITION).string("v0");
    });
    w.finish_message(start).unwrap();
    assert_eq!(w.as_bytes(), &hex("0000000d 09 a4 42 00000002 7630")[..]);
}

#[test]
fn position_response_from_traci_md_parses() {
    let body =
        hex("07 a4 00 00000000  1a b4 42 00000002 7630 01 4026000000000000 c013333333333333");
    let mut r = Reader::new(&body);
    let st = r.status().unwrap();
    assert_eq!((st.command, st.code, &*st.description), (0xa4, 0, ""));
    st.check(vehicle::GET, "v0").unwrap();
    let (id, mut c) = r.command().unwrap();
    assert_eq!(id, 0xb4);
    assert_eq!(c.u8().unwrap(), vehicle_var::POSITION);
    assert_eq!(c.string().unwrap(), "v0");
    assert_eq!(c.value().unwrap(), Value::Position2D(11.0, -4.8));
    assert!(c.is_empty() && r.is_empty());
}

#[test]
fn move_to_xy_request_matches_traci_md() {
    let m = MoveToXY {
        vehicle: "v0".into(),
        edge: String::new(),
        lane: 0,
        x: 100.0,
        y: -4.8,
        angle: 90.0,
        keep_route: 2,
        match_threshold: 100.0,
    };
    assert_eq!(m, MoveToXY::new("v0", 100.0, -4.8, 90.0));
    let mut w = Writer::new();
    let start = w.begin_message();
    m.write_command(&mut w);
    w.finish_message(start).unwrap();
    let want = hex(
        "00000042 3e c4 b4 00000002 7630 0f 00000007 0c 00000000 09 00000000 \
         0b 4059000000000000 0b c013333333333333 0b 4056800000000000 08 02 0b 4059000000000000",
    );
    assert_eq!(w.as_bytes(), &want[..]);
}

#[test]
fn status_is_parsed_by_its_string_length_not_its_length_byte() {
    // An error status whose length byte is wrong (as for long descriptions), then junk.
    let mut body = hex("07 c4 ff 0000000b");
    body.extend_from_slice(b"not known!!");
    body.extend_from_slice(&[0xde, 0xad]);
    let mut r = Reader::new(&body);
    let st = r.status().unwrap();
    assert_eq!(st.description, "not known!!");
    assert_eq!(r.remaining(), 2);
    match st.check(vehicle::SET, "ghost") {
        Err(TraciError::Status {
            command: 0xc4,
            code: 0xff,
            description,
            object,
        }) => assert_eq!(
            (description.as_str(), object.as_str()),
            ("not known!!", "ghost")
        ),
        other => panic!("{other:?}"),
    }
    // A status answering another command is a protocol error, not a Status.
    let ok = hex("07 02 00 00000000");
    let st = Reader::new(&ok).status().unwrap();
    assert!(matches!(st.check(0xa4, ""), Err(TraciError::Malformed(_))));
}

fn all_values() -> Vec<Value> {
    vec![
        Value::Position2D(11.0, -4.8),
        Value::Position3D(1.0, 2.0, -3.5),
        Value::UByte(255),
        Value::Byte(-2),
        Value::Int(crate::traci::constants::INVALID_INT),
        Value::Double(crate::traci::constants::INVALID_DOUBLE),
        Value::String("v0 ü".into()),
        Value::String(String::new()),
        Value::StringList(vec!["a".into(), String::new(), "ccc".into()]),
        Value::StringList(vec![]),
        Value::Compound(vec![
            Value::Int(1),
            Value::Compound(vec![Value::String("x".into())]),
            Value::Color(Color::rgb(1, 2, 3)),
        ]),
        Value::DoubleList(vec![0.5, -1.0]),
        Value::Color(Color {
            r: 10,
            g: 20,
            b: 30,
            a: 40,
        }),
    ]
}

#[test]
fn every_value_type_round_trips() {
    for v in all_values() {
        let mut w = Writer::new();
        w.value(&v);
        assert_eq!(w.as_bytes()[0], v.type_id());
        let mut r = Reader::new(w.as_bytes());
        assert_eq!(r.value().unwrap(), v);
        assert!(r.is_empty(), "{v:?} left bytes");
    }
    assert_eq!(
        Value::Double(crate::traci::constants::INVALID_DOUBLE).type_id(),
        0x0b
    );
    let mut w = Writer::new();
    w.f64(crate::traci::constants::INVALID_DOUBLE);
    assert_eq!(w.as_bytes(), &hex("c1d0000000000000")[..]);
}

#[test]
fn several_commands_frame_and_deframe_in_order() {
    let big = vec![7u8; 300];
    let msg = encode_message([(0x02, &[1, 2][..]), (0xa4, &big[..]), (0x7f, &[][..])]).unwrap();
    let mut body = Vec::new();
    read_message(&mut Cursor::new(&msg), &mut body).unwrap();
    assert_eq!(body.len() + 4, msg.len());
    let mut r = Reader::new(&body);
    let (id, c) = r.command().unwrap();
    assert_eq!((id, c.remaining()), (0x02, 2));
    let (id, c) = r.command().unwrap();
    assert_eq!((id, c.remaining()), (0xa4, 300));
    let (id, c) = r.command().unwrap();
    assert_eq!((id, c.remaining()), (0x7f, 0));
    assert!(r.is_empty());
}

#[test]
fn headers_are_short_up_to_255_and_extended_beyond() {
    for (content, header) in [(253usize, 2usize), (254, 6), (300, 6)] {
        let mut w = Writer::new();
        w.command(0x42, |w| {
            w.bytes(&vec![1; content]);
        });
        assert_eq!(w.len(), content + header, "content {content}");
        if header == 6 {
            assert_eq!(w.as_bytes()[0], 0);
            assert_eq!(&w.as_bytes()[1..5], &((content + 6) as i32).to_be_bytes());
        } else {
            assert_eq!(usize::from(w.as_bytes()[0]), content + 2);
        }
        let mut r = Reader::new(w.as_bytes());
        let (id, c) = r.command().unwrap();
        assert_eq!((id, c.remaining()), (0x42, content));
    }
    // A small command with an extended header (SUMO's subscription blocks) decodes too.
    let b = ext_block(0x55, &[9, 9]);
    let (id, c) = Reader::new(&b).command().unwrap();
    assert_eq!((id, c.remaining()), (0x55, 2));
}

/// A step reply after its status: a variable block with an error variable, and a
/// context block with two objects.
fn step_body() -> Vec<u8> {
    let mut var = Writer::new();
    var.string("v0").u8(3);
    var.u8(0x42).u8(0).value(&Value::Position2D(1.0, 2.0));
    var.u8(0x40).u8(0).typed_f64(3.5);
    var.u8(0x99).u8(0xff).typed_string("no such variable");
    let mut ctx = Writer::new();
    ctx.string("v0").u8(0xa4).u8(1).i32(2);
    ctx.string("v0").u8(0x40).u8(0).typed_f64(3.5);
    ctx.string("v1").u8(0x40).u8(0).typed_f64(4.5);
    let mut body = hex("07 02 00 00000000 00000002");
    body.extend(ext_block(0xe4, var.as_bytes()));
    body.extend(ext_block(0x94, ctx.as_bytes()));
    body
}

fn parse_step(body: &[u8]) -> Result<Vec<SubscriptionResult>> {
    let mut r = Reader::new(body);
    r.status()?.check(cmd::SIM_STEP, "")?;
    parse_step_results(&mut r)
}

#[test]
fn step_reply_with_variable_and_context_blocks_parses() {
    let subs = parse_step(&step_body()).unwrap();
    assert_eq!(subs.len(), 2);
    let v = &subs[0];
    assert_eq!((v.response_id, v.object_id.as_str()), (0xe4, "v0"));
    assert_eq!(v.get(0x42), Some(&Value::Position2D(1.0, 2.0)));
    assert_eq!(v.get(0x40), Some(&Value::Double(3.5)));
    assert_eq!(v.values[2], (0x99, Err("no such variable".to_owned())));
    assert!(v.context.is_none());
    let c = &subs[1];
    assert_eq!(c.response_id, 0x94);
    let ctx = c.context.as_ref().unwrap();
    assert_eq!(ctx.domain, 0xa4);
    let ids: Vec<&str> = ctx.objects.iter().map(|o| o.id.as_str()).collect();
    assert_eq!(ids, ["v0", "v1"]);
    assert_eq!(ctx.objects[1].values, vec![(0x40, Ok(Value::Double(4.5)))]);
}

#[test]
fn unknown_subscription_response_id_is_malformed() {
    let mut body = hex("07 02 00 00000000 00000001");
    body.extend(ext_block(0x33, &hex("00000000 00")));
    assert!(matches!(parse_step(&body), Err(TraciError::Malformed(_))));
}

#[test]
fn every_prefix_of_a_valid_message_is_an_error() {
    let msg = framed(&step_body());
    for cut in 0..msg.len() {
        let mut body = Vec::new();
        let res = read_message(&mut Cursor::new(&msg[..cut]), &mut body);
        match res {
            Err(TraciError::Closed) => assert_eq!(cut, 0),
            Err(TraciError::Truncated { needed, available }) => {
                assert!(available < needed && available == cut, "cut {cut}");
            }
            other => panic!("cut {cut}: {other:?}"),
        }
    }
    let body = step_body();
    for cut in 0..body.len() {
        assert!(
            parse_step(&body[..cut]).is_err(),
            "body cut at {cut} parsed"
        );
    }
    assert!(parse_step(&body).is_ok());
}

#[test]
fn out_of_range_message_lengths_are_refused() {
    for len in [i32::MIN, -1, 0, 3, (MAX_MESSAGE_LEN + 1) as i32, i32::MAX] {
        let mut bytes = len.to_be_bytes().to_vec();
        bytes.extend_from_slice(&[0; 16]);
        let mut body = Vec::new();
        match read_message(&mut Cursor::new(&bytes), &mut body) {
            Err(TraciError::Oversized { len: got, max }) => {
                assert_eq!((got, max), (i64::from(len), MAX_MESSAGE_LEN));
            }
            other => panic!("length {len}: {other:?}"),
        }
        assert!(body.capacity() < 1024, "allocated for a refused length");
    }
    // The smallest legal message is empty.
    let mut body = Vec::new();
    read_message(&mut Cursor::new(&hex("00000004")), &mut body).unwrap();
    assert!(body.is_empty());
}

#[test]
fn negative_and_oversized_counts_are_refused() {
    let cases = [
        hex("0c ffffffff"),                  // string length −1
        hex("0c 00000005 6162"),             // string longer than the data
        hex("0e 80000000"),                  // string list count i32::MIN
        hex("0e 3b9aca00 00000000"),         // a billion strings in 4 bytes
        hex("10 00000002 4026000000000000"), // two doubles, one present
        hex("0f 7fffffff 0900000001"),       // compound count far past the data
    ];
    for bytes in cases {
        match Reader::new(&bytes).value() {
            Err(TraciError::Oversized { .. } | TraciError::Truncated { .. }) => {}
            other => panic!("{bytes:02x?}: {other:?}"),
        }
    }
    let minus_one = hex("ffffffff");
    let mut r = Reader::new(&minus_one);
    assert!(matches!(
        r.count(1),
        Err(TraciError::Oversized { len: -1, .. })
    ));
}

#[test]
fn garbage_is_malformed_not_a_panic() {
    assert!(matches!(
        Reader::new(&[0x42, 0]).value(),
        Err(TraciError::Malformed(_))
    ));
    assert!(matches!(
        Reader::new(&[0x01, 0x00]).command(),
        Err(TraciError::Malformed(_))
    ));
    assert!(matches!(
        Reader::new(&hex("00 00000005 00")).command(),
        Err(TraciError::Malformed(_))
    ));
    assert!(matches!(
        Reader::new(&hex("00 ffffffff 00")).command(),
        Err(TraciError::Malformed(_))
    ));
    assert!(matches!(
        Reader::new(&hex("0c 00000002 c328")).value(),
        Err(TraciError::Malformed(_))
    ));
    // Deep COMPOUND nesting stops at a fixed depth instead of exhausting the stack.
    let mut deep = Vec::new();
    for _ in 0..100_000 {
        deep.extend_from_slice(&hex("0f 00000001"));
    }
    deep.extend_from_slice(&hex("07 01"));
    assert!(matches!(
        Reader::new(&deep).value(),
        Err(TraciError::Malformed(_))
    ));
}

/// Run every parser over `bytes`; only the absence of panics matters.
fn parse_everything(bytes: &[u8]) {
    let mut body = Vec::new();
    let _ = read_message(&mut Cursor::new(bytes), &mut body);
    let _ = parse_step(bytes);
    let _ = Reader::new(bytes).value();
    let _ = Reader::new(bytes).subscription();
    let _ = Reader::new(bytes).command();
    let _ = Reader::new(bytes).status();
    let mut r = Reader::new(bytes);
    let _ = parse_step_results(&mut r);
}

#[test]
fn random_garbage_never_panics() {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    for _ in 0..20_000 {
        let len = rng.below(80) as usize;
        let bytes: Vec<u8> = (0..len).map(|_| rng.next() as u8).collect();
        parse_everything(&bytes);
    }
}

#[test]
fn mutated_valid_replies_never_panic() {
    let valid = step_body();
    let mut rng = Rng(42);
    let mut ok = 0;
    for _ in 0..20_000 {
        let mut bytes = valid.clone();
        for _ in 0..=rng.below(4) {
            let i = rng.below(bytes.len() as u64) as usize;
            bytes[i] = match rng.below(4) {
                0 => 0,
                1 => 0xff,
                _ => rng.next() as u8,
            };
        }
        if parse_step(&bytes).is_ok() {
            ok += 1;
        }
        parse_everything(&bytes);
        parse_everything(&framed(&bytes));
    }
    // Mutating a double's bits still parses: the fuzz does reach deep into the reply.
    assert!(ok > 0);
}

#[test]
fn reader_reads_are_bounds_checked() {
    let mut r = Reader::new(&[1, 2, 3]);
    assert!(matches!(
        r.i32(),
        Err(TraciError::Truncated {
            needed: 4,
            available: 3
        })
    ));
    assert_eq!(r.u8().unwrap(), 1);
    assert!(r.take(usize::MAX).is_err());
    assert_eq!(r.take(2).unwrap(), &[2, 3]);
    assert!(r.u8().is_err() && r.f64().is_err() && r.i8().is_err());
}
