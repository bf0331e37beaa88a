//! Fault fixture: connects to a run's bus and publishes payloads that are not valid
//! messages on the keys it is given. `convoy-fault-publisher ENDPOINT COUNT KEY...`

use anyhow::{bail, Context, Result};
use convoy_node::BusConfig;
use std::time::Duration;
use zenoh::Wait;

fn main() -> Result<()> {
    convoy_node::bus::size_runtime();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [endpoint, count, keys @ ..] = args.as_slice() else {
        bail!("usage: convoy-fault-publisher ENDPOINT COUNT KEY...");
    };
    if keys.is_empty() {
        bail!("no keys given");
    }
    let count: u32 = count.parse().context("COUNT")?;
    let session = BusConfig::connect_to(endpoint).open()?;
    std::thread::sleep(Duration::from_millis(500));
    for i in 0..count {
        for key in keys {
            // Garbage of a few shapes: empty, random bytes, a wrong protocol version.
            let payload: Vec<u8> = match i % 3 {
                0 => Vec::new(),
                1 => vec![0xff; 7 + i as usize],
                _ => vec![0x09, 0x00, 0x01],
            };
            session
                .put(key.as_str(), payload)
                .wait()
                .map_err(|e| anyhow::anyhow!("put {key}: {e}"))?;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(300));
    let _ = session.close().wait();
    Ok(())
}
