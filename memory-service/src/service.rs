//! The memory service's loop: three queryables (retrieve, add, count) and a liveliness
//! token under the run's keys. Zenoh's callbacks only queue the query; one worker
//! thread owns the store and the embedder, decodes each query, answers it and counts
//! what it could not use. Every answer is a [`MemoryReply`]: the result, or why not.
//! An add is answered only once its batch is committed to disk.

use crate::embed::Embedder;
use crate::store::Store;
use convoy_node::vanish::Vanish;
use convoy_node::{BusConfig, BusError, Inbox, Malformed, Shutdown};
use convoy_proto::TaskKind;
use convoy_proto::{
    caps, decode_within, encode, keys, AddReply, AddRequest, MemoryCounts, MemoryReply,
    RetrieveRequest, Retrieved, RetrievedExample, RunId,
};
use std::time::{Duration, Instant};
use zenoh::{query::Query, sample::SampleKind, Wait};

/// Most experiences one retrieval returns.
pub const MAX_K: u32 = RetrieveRequest::MAX_K;
/// Most experiences one add carries.
pub const MAX_BATCH: usize = 10_000;

/// What the service counted while it ran.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServiceStats {
    pub retrieved: u64,
    pub added: u64,
    pub replaced: u64,
    pub rejected: u64,
    /// Queries refused with an error answer (malformed, invalid, failed, expired).
    pub errors: u64,
    /// Retrievals still queued when their asker had stopped waiting.
    pub expired: u64,
}

/// Why the service stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// How the service ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    Shutdown,
    CoordinatorGone,
}

enum Event {
    /// A retrieval and when it was queued.
    Retrieve(Query, Instant),
    Add(Query),
    Count(Query),
    /// The coordinator's token appeared (`true`: again, after a flap) or went.
    Coordinator(bool),
}

fn zerr(e: impl std::fmt::Display) -> BusError {
    BusError::Zenoh(e.to_string())
}

/// Serves `store` with `embedder` on `run`'s keys until `shutdown` (or, with
/// `follow_coordinator`, until the run's coordinator is gone).
pub fn serve(
    mut store: Store,
    mut embedder: Box<dyn Embedder>,
    bus: &BusConfig,
    run: &RunId,
    follow_coordinator: bool,
    shutdown: &Shutdown,
) -> Result<(Exit, ServiceStats), ServiceError> {
    let session = bus.open()?;
    let inbox: Inbox<Event> = Inbox::new();
    let mut queryables = Vec::new();
    for (key, kind) in [
        (keys::memory_retrieve(run), 0u8),
        (keys::memory_add(run), 1),
        (keys::memory_count(run), 2),
    ] {
        let tx = inbox.sender();
        queryables.push(
            session
                .declare_queryable(key)
                .callback(move |q| {
                    let _ = tx.send(match kind {
                        0 => Event::Retrieve(q, Instant::now()),
                        1 => Event::Add(q),
                        _ => Event::Count(q),
                    });
                })
                .wait()
                .map_err(zerr)?,
        );
    }
    let _coordinator = if follow_coordinator {
        let tx = inbox.sender();
        Some(
            session
                .liveliness()
                .declare_subscriber(keys::coordinator_alive(run))
                .callback(move |s| {
                    let _ = tx.send(Event::Coordinator(s.kind() == SampleKind::Put));
                })
                .wait()
                .map_err(zerr)?,
        )
    } else {
        None
    };
    let _token = session
        .liveliness()
        .declare_token(keys::memory_alive(run))
        .wait()
        .map_err(zerr)?;
    let at_start = counts(&store);
    tracing::info!(
        run = %run,
        embedder = %at_start.embedder,
        avoid = at_start.avoid,
        join = at_start.join,
        leave = at_start.leave,
        escort = at_start.escort,
        "memory service ready"
    );

    let malformed = Malformed::default();
    let mut stats = ServiceStats::default();
    // The coordinator's token, watched: a link that flapped is waited out.
    let mut coordinator = Vanish::new(
        "coordinator",
        keys::coordinator_alive(run),
        convoy_node::vanish::flap_grace(bus.lease_ms),
    );
    let joined_through = convoy_node::vanish::joined_through(&bus.connect);
    let exit = loop {
        if shutdown.is_triggered() {
            break Exit::Shutdown;
        }
        if coordinator.gone(&session, &joined_through) {
            break Exit::CoordinatorGone;
        }
        let Some(event) = inbox.recv_deadline(Instant::now() + Duration::from_millis(100)) else {
            continue;
        };
        match event {
            Event::Coordinator(alive) => coordinator.event(&session, alive),
            Event::Retrieve(q, queued) => {
                let reply = decode_query::<RetrieveRequest>(&q, &malformed).and_then(|r| {
                    let waited = queued.elapsed();
                    if r.wait_ms > 0 && waited > Duration::from_millis(u64::from(r.wait_ms)) {
                        stats.expired += 1;
                        return Err(format!(
                            "expired: queued {} ms, the asker waits {} ms",
                            waited.as_millis(),
                            r.wait_ms
                        ));
                    }
                    retrieve(&store, embedder.as_mut(), &r)
                });
                if reply.is_ok() {
                    stats.retrieved += 1;
                }
                answer(&q, reply, &mut stats);
            }
            Event::Add(q) => {
                let reply = decode_query::<AddRequest>(&q, &malformed)
                    .and_then(|r| add(&mut store, embedder.as_mut(), r));
                if let Ok(a) = &reply {
                    stats.added += u64::from(a.added);
                    stats.replaced += u64::from(a.replaced);
                    stats.rejected += a.rejected.len() as u64;
                }
                answer(&q, reply, &mut stats);
            }
            Event::Count(q) => answer(&q, Ok(counts(&store)), &mut stats),
        }
    };
    tracing::info!(
        ?exit,
        ?stats,
        malformed = malformed.get(),
        "memory service done"
    );
    Ok((exit, stats))
}

fn decode_query<T: serde::de::DeserializeOwned>(
    q: &Query,
    malformed: &Malformed,
) -> Result<T, String> {
    let Some(payload) = q.payload() else {
        malformed.count(q.key_expr().as_str(), &"a query without a payload");
        return Err("a query without a payload".into());
    };
    decode_within::<T>(&payload.to_bytes(), caps::MEMORY).map_err(|e| {
        malformed.count(q.key_expr().as_str(), &e);
        format!("malformed query: {e}")
    })
}

fn answer<T: serde::Serialize>(q: &Query, reply: MemoryReply<T>, stats: &mut ServiceStats) {
    if let Err(why) = &reply {
        stats.errors += 1;
        tracing::debug!(key = %q.key_expr(), %why, "memory query refused");
    }
    if let Err(e) = q.reply(q.key_expr().clone(), encode(&reply)).wait() {
        tracing::warn!(key = %q.key_expr(), error = %e, "cannot answer a memory query");
    }
}

/// Experiences per pool and the embedder.
pub fn counts(store: &Store) -> MemoryCounts {
    let n = |p| store.count(p) as u64;
    MemoryCounts {
        avoid: n(TaskKind::Avoid),
        join: n(TaskKind::Join),
        leave: n(TaskKind::Leave),
        escort: n(TaskKind::Escort),
        embedder: store.embedder().name.clone(),
        dim: store.embedder().dim,
        format: store.format(),
    }
}

/// A request's scene format against the store's: a prompt would show the example in
/// one text beside the scene in another.
fn same_format(store: &Store, asked: convoy_proto::SceneFormat) -> MemoryReply<()> {
    if asked == store.format() {
        return Ok(());
    }
    Err(format!(
        "the request is in the {asked} scene text, this memory's store holds {}: one store, one scene format (start the memory on the store of {asked})",
        store.format()
    ))
}

/// One retrieval: embed the description (unless the query brings its embedding), then
/// the top-k of the task's pool.
pub fn retrieve(
    store: &Store,
    embedder: &mut dyn Embedder,
    r: &RetrieveRequest,
) -> MemoryReply<Retrieved> {
    same_format(store, r.format)?;
    let pool = Some(r.task)
        .filter(|t| t.is_task())
        .ok_or_else(|| format!("task {} has no pool", r.task.as_str()))?;
    if r.k > MAX_K {
        return Err(format!("k = {} (at most {MAX_K})", r.k));
    }
    if r.description.trim().is_empty() && r.embedding.is_none() {
        return Err("an empty description".into());
    }
    let started = Instant::now();
    let query = match &r.embedding {
        Some(v) => v.clone(),
        None => embedder
            .embed(&[r.description.as_str()])
            .map_err(|e| e.to_string())?
            .pop()
            .ok_or("the embedder gave no vector")?,
    };
    let embedded = Instant::now();
    let hits = store
        .search(pool, &query, r.k as usize)
        .map_err(|e| e.to_string())?;
    let searched = Instant::now();
    Ok(Retrieved {
        examples: hits
            .into_iter()
            .map(|h| RetrievedExample {
                id: h.id,
                score: h.score,
                human: h.experience.human,
                response: h.experience.response,
                action: h.experience.action,
            })
            .collect(),
        embed_us: micros(embedded - started),
        search_us: micros(searched - embedded),
    })
}

/// One add: embed every description in one call, then one durable transaction.
pub fn add(store: &mut Store, embedder: &mut dyn Embedder, r: AddRequest) -> MemoryReply<AddReply> {
    same_format(store, r.format)?;
    if r.experiences.len() > MAX_BATCH {
        return Err(format!(
            "{} experiences in one add (at most {MAX_BATCH})",
            r.experiences.len()
        ));
    }
    let mut reply = AddReply {
        added: 0,
        replaced: 0,
        rejected: Vec::new(),
    };
    let index = |i: usize| u32::try_from(i).unwrap_or(u32::MAX);
    // Everything but the embedding is checked first, so that only valid texts reach
    // the embedder (a remote one may refuse a whole request over one bad text).
    let probe = vec![1.0; store.embedder().dim as usize];
    let mut valid = Vec::with_capacity(r.experiences.len());
    for (i, e) in r.experiences.into_iter().enumerate() {
        let check = e.clone().with_embedding(probe.clone());
        match store.validate(&check) {
            Ok(_) => valid.push((i, e)),
            Err(why) => reply.rejected.push((index(i), why.to_string())),
        }
    }
    let texts: Vec<&str> = valid.iter().map(|(_, e)| e.description.as_str()).collect();
    let vectors: Vec<Result<Vec<f32>, String>> = match embedder.embed(&texts) {
        Ok(vs) if vs.len() == texts.len() => vs.into_iter().map(Ok).collect(),
        // One text at a time, so that one the embedder refuses costs only itself.
        _ => texts
            .iter()
            .map(|t| {
                embedder
                    .embed(&[t])
                    .map_err(|e| e.to_string())?
                    .pop()
                    .ok_or_else(|| "the embedder gave no vector".to_owned())
            })
            .collect(),
    };
    let mut batch = Vec::with_capacity(valid.len());
    let mut at = Vec::with_capacity(valid.len());
    for ((i, e), v) in valid.into_iter().zip(vectors) {
        match v {
            Ok(v) => {
                batch.push(e.with_embedding(v));
                at.push(i);
            }
            Err(why) => reply.rejected.push((index(i), why)),
        }
    }
    let results = store.add_many(&batch).map_err(|e| e.to_string())?;
    for (i, r) in at.into_iter().zip(results) {
        match r {
            Ok(a) if a.replaced => reply.replaced += 1,
            Ok(_) => reply.added += 1,
            Err(e) => reply.rejected.push((index(i), e.to_string())),
        }
    }
    reply.rejected.sort_by_key(|r| r.0);
    Ok(reply)
}

fn micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}
