//! The one way convoy's processes subscribe to a message key: every sample is size-
//! checked against its kind's cap before anything else, decoded, checked by the
//! receiver, and then delivered; whatever fails is dropped and counted with its key and
//! reason ([`Malformed`], which logs the first of each and then every hundredth).
//! Nothing a peer sends can panic a callback or reach a process half-checked.

use crate::bus::{BusError, Result};
use crate::inbox::Why;
use crate::Malformed;
use serde::de::DeserializeOwned;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use zenoh::{pubsub::Subscriber, Session, Wait};

/// Where a subscriber's counts go: the process's malformed-message counter, and
/// optionally a count of every sample that arrived (good or bad).
#[derive(Debug, Clone, Default)]
pub struct Counters {
    pub malformed: Malformed,
    pub samples: Option<Arc<AtomicU64>>,
}

/// Why a receiver refuses a message, and what it saw (for the log).
pub type Refusal = (Why, String);

/// Declares a subscriber on `key` for messages of type `T` of at most `cap` bytes.
/// `deliver` gets each decoded message with the key it arrived on and may refuse it
/// (`Err(refusal)`, counted by its reason).
pub fn subscribe<T, F>(
    session: &Session,
    key: String,
    cap: usize,
    counters: &Counters,
    deliver: F,
) -> Result<Subscriber<()>>
where
    T: DeserializeOwned,
    F: Fn(&str, T) -> std::result::Result<(), Refusal> + Send + Sync + 'static,
{
    subscribe_opened(
        session,
        key,
        cap,
        counters,
        |_, bytes| Ok(Some(bytes.len())),
        deliver,
    )
}

/// [`subscribe`] with an envelope: `open` sees each sample's bytes (already within
/// `cap`) before they are decoded and says how many of its leading bytes are the
/// message (`Some(n)`; a signature may follow), that the sample is not for this
/// process (`None`: dropped, not counted), or why it is refused (`Err`, counted).
pub fn subscribe_opened<T, O, F>(
    session: &Session,
    key: String,
    cap: usize,
    counters: &Counters,
    open: O,
    deliver: F,
) -> Result<Subscriber<()>>
where
    T: DeserializeOwned,
    O: Fn(&str, &[u8]) -> std::result::Result<Option<usize>, Refusal> + Send + Sync + 'static,
    F: Fn(&str, T) -> std::result::Result<(), Refusal> + Send + Sync + 'static,
{
    let counters = counters.clone();
    session
        .declare_subscriber(key)
        .callback(move |s| {
            if let Some(n) = &counters.samples {
                n.fetch_add(1, Ordering::Relaxed);
            }
            let key = s.key_expr().as_str();
            let bad = |(why, detail): Refusal| counters.malformed.refuse(why, key, &detail);
            // The cap before the bytes are even gathered into one buffer.
            let len = s.payload().len();
            if len > cap {
                return bad((
                    Why::TooLarge,
                    format!("{len} B (at most {cap} B on this key)"),
                ));
            }
            let bytes = s.payload().to_bytes();
            let end = match open(key, &bytes) {
                Ok(Some(end)) => end.min(bytes.len()),
                Ok(None) => return,
                Err(refusal) => return bad(refusal),
            };
            match convoy_proto::decode_within::<T>(&bytes[..end], cap) {
                Ok(message) => {
                    if let Err(refusal) = deliver(key, message) {
                        bad(refusal);
                    }
                }
                Err(e @ convoy_proto::DecodeError::TooLarge { .. }) => {
                    bad((Why::TooLarge, e.to_string()))
                }
                Err(e) => bad((Why::Undecodable, e.to_string())),
            }
        })
        .wait()
        .map_err(|e| BusError::Zenoh(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use convoy_proto::{encode, Control};
    use std::time::{Duration, Instant};

    /// Two sessions linked over loopback: what one puts, the other's subscriber of
    /// [`subscribe`] delivers, counts or drops.
    #[test]
    fn too_large_undecodable_and_refused_messages_are_counted_and_good_ones_delivered() {
        let port = crate::bus::free_port().unwrap();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let listener = crate::BusConfig {
            listen: vec![endpoint.clone()],
            ..crate::BusConfig::default()
        }
        .open()
        .unwrap();
        let talker = crate::BusConfig::connect_to(&endpoint).open().unwrap();
        let counters = Counters {
            samples: Some(Arc::new(AtomicU64::new(0))),
            ..Counters::default()
        };
        let delivered = Arc::new(AtomicU64::new(0));
        let d = delivered.clone();
        let _sub = subscribe::<Control, _>(
            &listener,
            "t/**".to_owned(),
            64,
            &counters,
            move |key, _c| {
                if key.ends_with("refused") {
                    return Err((Why::WrongSender, "not this one".to_owned()));
                }
                d.fetch_add(1, Ordering::SeqCst);
                Ok(())
            },
        )
        .unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        // Until the subscription has reached the talker, puts may be lost: repeat the
        // good one until it arrives, then send one of each.
        while delivered.load(Ordering::SeqCst) == 0 && Instant::now() < deadline {
            talker
                .put("t/ok", encode(&Control::Shutdown))
                .wait()
                .unwrap();
            std::thread::sleep(Duration::from_millis(50));
        }
        let good = delivered.load(Ordering::SeqCst);
        talker.put("t/big", vec![0u8; 65]).wait().unwrap();
        talker.put("t/garbage", b"garbage".to_vec()).wait().unwrap();
        talker
            .put("t/refused", encode(&Control::Shutdown))
            .wait()
            .unwrap();
        talker
            .put("t/ok", encode(&Control::Shutdown))
            .wait()
            .unwrap();
        while delivered.load(Ordering::SeqCst) <= good && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        // In order on one session: the three bad ones came before the last good one.
        assert!(delivered.load(Ordering::SeqCst) > good, "the last good one");
        assert_eq!(counters.malformed.get(), 3, "too large, garbage, refused");
        let by = counters.malformed.counts();
        assert_eq!(
            (
                by.too_large,
                by.undecodable,
                by.wrong_sender,
                by.bad_signature
            ),
            (1, 1, 1, 0)
        );
        let samples = counters.samples.as_ref().unwrap().load(Ordering::SeqCst);
        assert!(samples >= 5, "every sample is counted: {samples}");
        let _ = talker.close().wait();
        let _ = listener.close().wait();
    }
}
