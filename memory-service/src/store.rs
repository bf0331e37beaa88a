//! The durable store. redb (pure Rust, ACID, one file; an acknowledged commit is on
//! disk, so it survives `kill -9`) keeps every experience; the embeddings are mirrored
//! in memory, unit-normalised and contiguous per pool, so that a search is one pass of
//! dot products (exact search, until a benchmark says otherwise).
//!
//! The file records its schema version, the embedder (name and dimension) it was built
//! with and the scene format its texts are written in (a store without the key is
//! ours: it predates the key); opening it with another embedder or format, or a schema
//! this build does not know, is refused with a clear error. An experience whose description is already in its
//! pool replaces that one instead of adding a duplicate.

use convoy_proto::{Experience, Outcome, SceneFormat, TaskKind};
use redb::{Database, ReadableTable, TableDefinition};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The schema this build writes and reads.
pub const SCHEMA_VERSION: u32 = 1;

const META: TableDefinition<&str, &[u8]> = TableDefinition::new("meta");

/// Longest description, human message or response kept, bytes.
const TEXT_CAP: usize = 256 * 1024;

/// A pool is a task's ([`TaskKind::TASKS`]): its table of the store. A CAV that has
/// left has none.
fn pool_of(task: TaskKind) -> Option<TaskKind> {
    Some(task).filter(|t| t.is_task())
}

/// The table of `pool`'s records.
fn records(pool: TaskKind) -> TableDefinition<'static, u64, &'static [u8]> {
    TableDefinition::new(pool.as_str())
}

/// The embedder a store is built with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EmbedderInfo {
    pub name: String,
    pub dim: u32,
}

/// Why the store refused.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("memory store {path}: {why}")]
    Db { path: PathBuf, why: String },
    #[error("memory store {path} has schema version {found}; this build reads version {SCHEMA_VERSION}: export it with the build that wrote it and import it here")]
    Schema { path: PathBuf, found: u32 },
    #[error("memory store {path} holds {store_name} embeddings of dimension {store_dim}, not {name} of dimension {dim}: one store, one embedder")]
    Embedder {
        path: PathBuf,
        store_name: String,
        store_dim: u32,
        name: String,
        dim: u32,
    },
    #[error("memory store {path} holds experiences in the {found} scene text, not {wanted}: one store, one scene format (each format has its own default store; `convoy memory seed --profile reference` fills the reference's)")]
    Format {
        path: PathBuf,
        found: SceneFormat,
        wanted: SceneFormat,
    },
    #[error("memory store {path} holds experiences in the scene text {found:?}, which this build does not read (it writes {}): it is of another version; `convoy memory seed` fills a store of this build's (`convoy run` re-seeds its default store itself)", SceneFormat::names())]
    UnknownFormat { path: PathBuf, found: String },
    #[error("invalid experience: {0}")]
    Invalid(String),
}

impl StoreError {
    /// The store is of another version (its schema or its scene format): readable by
    /// the build that wrote it, not by this one.
    pub fn other_version(&self) -> bool {
        matches!(
            self,
            StoreError::Schema { .. } | StoreError::UnknownFormat { .. }
        )
    }
}

/// What an add did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Added {
    pub pool: TaskKind,
    pub id: u64,
    /// An experience with the same description was there and was replaced.
    pub replaced: bool,
}

/// A search result.
#[derive(Debug, Clone, PartialEq)]
pub struct Hit {
    pub id: u64,
    /// Cosine similarity to the query, in [−1, 1].
    pub score: f32,
    pub experience: Experience,
}

/// One pool's in-memory mirror.
#[derive(Debug, Default)]
struct Mirror {
    ids: Vec<u64>,
    /// `ids.len() × dim` unit vectors, row by row.
    vectors: Vec<f32>,
    /// The same rows quantised to `i8` (`vector ≈ scale × code`), a quarter of the bytes
    /// for the first pass of a search.
    codes: Vec<i8>,
    scales: Vec<f32>,
    /// Whether the row is a success, the only experiences a search returns.
    success: Vec<bool>,
    by_description: HashMap<String, usize>,
    next_id: u64,
}

impl Mirror {
    fn push(&mut self, id: u64, description: &str, unit: &[f32], success: bool) {
        self.by_description
            .insert(description.to_owned(), self.ids.len());
        self.ids.push(id);
        self.vectors.extend_from_slice(unit);
        let (scale, codes) = quantise(unit);
        self.codes.extend(codes);
        self.scales.push(scale);
        self.success.push(success);
        self.next_id = self.next_id.max(id + 1);
    }

    fn replace(&mut self, row: usize, unit: &[f32], success: bool) {
        let dim = unit.len();
        self.vectors[row * dim..(row + 1) * dim].copy_from_slice(unit);
        let (scale, codes) = quantise(unit);
        self.codes[row * dim..(row + 1) * dim].copy_from_slice(&codes);
        self.scales[row] = scale;
        self.success[row] = success;
    }

    fn rows(&self, dim: usize) -> Rows<'_> {
        Rows {
            dim,
            vectors: &self.vectors,
            codes: &self.codes,
            scales: &self.scales,
            success: &self.success,
        }
    }
}

/// The store.
#[derive(Debug)]
pub struct Store {
    path: PathBuf,
    db: Database,
    embedder: EmbedderInfo,
    format: SceneFormat,
    mirrors: HashMap<TaskKind, Mirror>,
}

/// A store's scene format as its meta table records it (none: from before the key,
/// [`SceneFormat::UNKEYED`]).
fn format_in(path: &Path, v: Option<Vec<u8>>) -> Result<SceneFormat, StoreError> {
    let name = v.map_or_else(
        || SceneFormat::UNKEYED.to_owned(),
        |v| String::from_utf8_lossy(&v).into_owned(),
    );
    SceneFormat::parse(&name).ok_or_else(|| StoreError::UnknownFormat {
        path: path.to_owned(),
        found: name.chars().take(64).collect(),
    })
}

impl Store {
    /// Opens (or creates) the store at `path` for `embedder` and texts in `format`.
    pub fn open(
        path: &Path,
        embedder: &EmbedderInfo,
        format: SceneFormat,
    ) -> Result<Self, StoreError> {
        let db_err = |e: &dyn std::fmt::Display| StoreError::Db {
            path: path.to_owned(),
            why: e.to_string(),
        };
        if embedder.dim == 0 {
            return Err(StoreError::Invalid("an embedder of dimension 0".into()));
        }
        let db = create(path)?;
        let tx = db.begin_write().map_err(|e| db_err(&e))?;
        {
            let mut meta = tx.open_table(META).map_err(|e| db_err(&e))?;
            let get =
                |meta: &redb::Table<&str, &[u8]>, k: &str| -> Result<Option<Vec<u8>>, StoreError> {
                    Ok(meta
                        .get(k)
                        .map_err(|e| db_err(&e))?
                        .map(|v| v.value().to_vec()))
                };
            match get(&meta, "schema")? {
                None => {
                    meta.insert("schema", SCHEMA_VERSION.to_le_bytes().as_slice())
                        .map_err(|e| db_err(&e))?;
                    meta.insert("embedder", embedder.name.as_bytes())
                        .map_err(|e| db_err(&e))?;
                    meta.insert("dim", embedder.dim.to_le_bytes().as_slice())
                        .map_err(|e| db_err(&e))?;
                    meta.insert("scene_format", format.as_str().as_bytes())
                        .map_err(|e| db_err(&e))?;
                }
                Some(v) => {
                    let found = u32_of(&v).ok_or_else(|| db_err(&"a malformed schema version"))?;
                    if found != SCHEMA_VERSION {
                        return Err(StoreError::Schema {
                            path: path.to_owned(),
                            found,
                        });
                    }
                    let store_name = get(&meta, "embedder")?
                        .map(|v| String::from_utf8_lossy(&v).into_owned())
                        .unwrap_or_default();
                    let store_dim = get(&meta, "dim")?.as_deref().and_then(u32_of).unwrap_or(0);
                    if store_name != embedder.name || store_dim != embedder.dim {
                        return Err(StoreError::Embedder {
                            path: path.to_owned(),
                            store_name,
                            store_dim,
                            name: embedder.name.clone(),
                            dim: embedder.dim,
                        });
                    }
                    let found = format_in(path, get(&meta, "scene_format")?)?;
                    if found != format {
                        return Err(StoreError::Format {
                            path: path.to_owned(),
                            found,
                            wanted: format,
                        });
                    }
                }
            }
            for pool in TaskKind::TASKS {
                tx.open_table(records(pool)).map_err(|e| db_err(&e))?;
            }
        }
        tx.commit().map_err(|e| db_err(&e))?;

        let mut store = Self {
            path: path.to_owned(),
            db,
            embedder: embedder.clone(),
            format,
            mirrors: HashMap::new(),
        };
        store.load_mirrors()?;
        Ok(store)
    }

    /// The embedder the store at `path` was built with and the scene format of its
    /// texts (its schema checked), without loading anything else.
    pub fn identity_of(path: &Path) -> Result<(EmbedderInfo, SceneFormat), StoreError> {
        let db_err = |e: &dyn std::fmt::Display| StoreError::Db {
            path: path.to_owned(),
            why: e.to_string(),
        };
        let db = create(path)?;
        let tx = db.begin_read().map_err(|e| db_err(&e))?;
        let meta = tx
            .open_table(META)
            .map_err(|e| db_err(&format!("not a convoy memory store ({e})")))?;
        let get = |k: &str| -> Result<Option<Vec<u8>>, StoreError> {
            Ok(meta
                .get(k)
                .map_err(|e| db_err(&e))?
                .map(|v| v.value().to_vec()))
        };
        let found = get("schema")?
            .as_deref()
            .and_then(u32_of)
            .ok_or_else(|| db_err(&"no schema version: not a convoy memory store"))?;
        if found != SCHEMA_VERSION {
            return Err(StoreError::Schema {
                path: path.to_owned(),
                found,
            });
        }
        let name = get("embedder")?
            .map(|v| String::from_utf8_lossy(&v).into_owned())
            .unwrap_or_default();
        let dim = get("dim")?.as_deref().and_then(u32_of).unwrap_or(0);
        let format = format_in(path, get("scene_format")?)?;
        Ok((EmbedderInfo { name, dim }, format))
    }

    fn db_err(&self, e: &dyn std::fmt::Display) -> StoreError {
        StoreError::Db {
            path: self.path.clone(),
            why: e.to_string(),
        }
    }

    fn load_mirrors(&mut self) -> Result<(), StoreError> {
        let tx = self.db.begin_read().map_err(|e| self.db_err(&e))?;
        for pool in TaskKind::TASKS {
            let table = tx.open_table(records(pool)).map_err(|e| self.db_err(&e))?;
            let mut mirror = Mirror::default();
            for row in table.iter().map_err(|e| self.db_err(&e))? {
                let (k, v) = row.map_err(|e| self.db_err(&e))?;
                let id = k.value();
                let exp: Experience = postcard::from_bytes(v.value()).map_err(|e| {
                    self.db_err(&format!("record {} of {}: {e}", id, pool.as_str()))
                })?;
                let unit = unit(&exp.embedding)
                    .ok_or_else(|| self.db_err(&format!("record {id} has a zero embedding")))?;
                if unit.len() != self.embedder.dim as usize {
                    return Err(self.db_err(&format!(
                        "record {id} has {} values, not the store's {}",
                        unit.len(),
                        self.embedder.dim
                    )));
                }
                mirror.push(id, &exp.description, &unit, exp.outcome == Outcome::Success);
            }
            self.mirrors.insert(pool, mirror);
        }
        Ok(())
    }

    pub fn embedder(&self) -> &EmbedderInfo {
        &self.embedder
    }

    /// The scene format of the store's texts.
    pub fn format(&self) -> SceneFormat {
        self.format
    }

    /// Checks `exp` against the store: a task with a pool, an embedding of the store's
    /// dimension with finite, not all zero values, an action, texts within bounds.
    pub fn validate(&self, exp: &Experience) -> Result<TaskKind, StoreError> {
        let bad = |s: String| Err(StoreError::Invalid(s));
        let Some(pool) = pool_of(exp.task) else {
            return bad(format!("task {} has no pool", exp.task.as_str()));
        };
        if exp.embedding.len() != self.embedder.dim as usize {
            return bad(format!(
                "an embedding of {} values; the store's embedder {} gives {}",
                exp.embedding.len(),
                self.embedder.name,
                self.embedder.dim
            ));
        }
        if unit(&exp.embedding).is_none() {
            return bad("an embedding that is zero or not finite".into());
        }
        if exp.description.trim().is_empty() {
            return bad("an empty description".into());
        }
        for (name, text) in [
            ("description", &exp.description),
            ("human message", &exp.human),
            ("response", &exp.response),
        ] {
            if text.len() > TEXT_CAP {
                return bad(format!(
                    "a {name} of {} bytes (at most {TEXT_CAP})",
                    text.len()
                ));
            }
        }
        Ok(pool)
    }

    /// Adds `exp` durably (committed before this returns), replacing the experience of
    /// its pool with the same description if there is one.
    pub fn add(&mut self, exp: &Experience) -> Result<Added, StoreError> {
        let mut results = self.add_many(std::slice::from_ref(exp))?;
        results
            .pop()
            .unwrap_or_else(|| Err(StoreError::Invalid("nothing added".into())))
    }

    /// Adds every valid experience of `batch` in one durable transaction (committed
    /// before this returns); each gets its own result, an invalid one its reason. A
    /// description already in its pool, or earlier in the batch, replaces that one. The
    /// outer error means nothing was written.
    pub fn add_many(
        &mut self,
        batch: &[Experience],
    ) -> Result<Vec<Result<Added, StoreError>>, StoreError> {
        // Plan every write against the mirror and the batch so far.
        let mut planned: HashMap<(TaskKind, &str), u64> = HashMap::new();
        let mut next: HashMap<TaskKind, u64> = HashMap::new();
        let mut results = Vec::with_capacity(batch.len());
        let mut writes: Vec<(TaskKind, u64, Vec<u8>, usize)> = Vec::new();
        for (i, exp) in batch.iter().enumerate() {
            let pool = match self.validate(exp) {
                Ok(p) => p,
                Err(e) => {
                    results.push(Err(e));
                    continue;
                }
            };
            let bytes = match postcard::to_allocvec(exp) {
                Ok(b) => b,
                Err(e) => {
                    results.push(Err(StoreError::Invalid(e.to_string())));
                    continue;
                }
            };
            let mirror = self.mirrors.entry(pool).or_default();
            let existing = planned
                .get(&(pool, exp.description.as_str()))
                .copied()
                .or_else(|| {
                    mirror
                        .by_description
                        .get(&exp.description)
                        .map(|&row| mirror.ids[row])
                });
            let id = existing.unwrap_or_else(|| {
                let n = next.entry(pool).or_insert(mirror.next_id);
                *n += 1;
                *n - 1
            });
            planned.insert((pool, exp.description.as_str()), id);
            results.push(Ok(Added {
                pool,
                id,
                replaced: existing.is_some(),
            }));
            writes.push((pool, id, bytes, i));
        }
        if writes.is_empty() {
            return Ok(results);
        }
        let tx = self.db.begin_write().map_err(|e| self.db_err(&e))?;
        for pool in TaskKind::TASKS {
            let mut table = tx.open_table(records(pool)).map_err(|e| self.db_err(&e))?;
            for (_, id, bytes, _) in writes.iter().filter(|w| w.0 == pool) {
                table
                    .insert(*id, bytes.as_slice())
                    .map_err(|e| self.db_err(&e))?;
            }
        }
        tx.commit().map_err(|e| self.db_err(&e))?;
        // Only once it is on disk does the mirror change.
        for (pool, id, _, i) in writes {
            let exp = &batch[i];
            // Validated above: a finite, non-zero embedding of the store's dimension.
            let unit = unit(&exp.embedding).unwrap_or_default();
            let mirror = self.mirrors.entry(pool).or_default();
            let success = exp.outcome == Outcome::Success;
            match mirror.by_description.get(&exp.description).copied() {
                Some(row) => mirror.replace(row, &unit, success),
                None => mirror.push(id, &exp.description, &unit, success),
            }
        }
        Ok(results)
    }

    /// Experiences in `pool`.
    pub fn count(&self, pool: TaskKind) -> usize {
        self.mirrors.get(&pool).map_or(0, |m| m.ids.len())
    }

    /// The `k` successful experiences of `pool` most similar to `query` (cosine), best
    /// first; ties go to the older experience. Experiences of episodes that failed
    /// (`--memory-writeback always`, imports) are kept and exported, never retrieved:
    /// the prompt calls its examples past successes.
    pub fn search(&self, pool: TaskKind, query: &[f32], k: usize) -> Result<Vec<Hit>, StoreError> {
        if query.len() != self.embedder.dim as usize {
            return Err(StoreError::Invalid(format!(
                "a query of {} values; the store's embedder gives {}",
                query.len(),
                self.embedder.dim
            )));
        }
        let q = unit(query)
            .ok_or_else(|| StoreError::Invalid("a query that is zero or not finite".into()))?;
        let Some(mirror) = self.mirrors.get(&pool) else {
            return Ok(Vec::new());
        };
        let dim = self.embedder.dim as usize;
        let scored = top_k(&mirror.rows(dim), &q, k)?;
        let tx = self.db.begin_read().map_err(|e| self.db_err(&e))?;
        let table = tx.open_table(records(pool)).map_err(|e| self.db_err(&e))?;
        scored
            .into_iter()
            .map(|(score, i)| {
                let id = mirror.ids[i];
                let row = table
                    .get(id)
                    .map_err(|e| self.db_err(&e))?
                    .ok_or_else(|| self.db_err(&format!("record {id} is gone")))?;
                let experience = postcard::from_bytes(row.value())
                    .map_err(|e| self.db_err(&format!("record {id}: {e}")))?;
                Ok(Hit {
                    id,
                    score,
                    experience,
                })
            })
            .collect()
    }

    /// Every experience of `pool`, oldest first (for export).
    pub fn all(&self, pool: TaskKind) -> Result<Vec<Experience>, StoreError> {
        let tx = self.db.begin_read().map_err(|e| self.db_err(&e))?;
        let table = tx.open_table(records(pool)).map_err(|e| self.db_err(&e))?;
        let mut out = Vec::new();
        for row in table.iter().map_err(|e| self.db_err(&e))? {
            let (k, v) = row.map_err(|e| self.db_err(&e))?;
            out.push(
                postcard::from_bytes(v.value())
                    .map_err(|e| self.db_err(&format!("record {}: {e}", k.value())))?,
            );
        }
        Ok(out)
    }
}

/// Opens or creates the database file, saying plainly when another process holds it.
fn create(path: &Path) -> Result<Database, StoreError> {
    Database::create(path).map_err(|e| StoreError::Db {
        path: path.to_owned(),
        why: match e {
            redb::DatabaseError::DatabaseAlreadyOpen => {
                "in use by another process (a running convoy-memory or convoy run?): stop it, or use another --memory".to_owned()
            }
            other => other.to_string(),
        },
    })
}

fn u32_of(b: &[u8]) -> Option<u32> {
    Some(u32::from_le_bytes(b.try_into().ok()?))
}

/// Rows scanned per thread before a search is split across the cores.
const ROWS_PER_THREAD: usize = 2048;

/// Higher score first; ties to the older (lower) row.
fn by_score(a: &(f32, usize), b: &(f32, usize)) -> std::cmp::Ordering {
    b.0.total_cmp(&a.0).then(a.1.cmp(&b.1))
}

/// A pool's rows as a search reads them.
struct Rows<'a> {
    dim: usize,
    vectors: &'a [f32],
    codes: &'a [i8],
    scales: &'a [f32],
    success: &'a [bool],
}

/// Each row as `scale × code` with `code` in −127..=127: the error of a value is at most
/// `scale / 2`.
fn quantise(v: &[f32]) -> (f32, Vec<i8>) {
    let max = v.iter().fold(0f32, |m, x| m.max(x.abs()));
    let scale = if max > 0.0 { max / 127.0 } else { 1.0 };
    let codes = v
        .iter()
        .map(|x| (x / scale).round().clamp(-127.0, 127.0) as i8)
        .collect();
    (scale, codes)
}

/// The best `k` rows by dot product with the unit query `q`, best first, as (score,
/// row): exactly what one pass of f32 dot products would give, ties to the older row.
///
/// Two passes, so that a search reads a quarter of the bytes: the `i8` codes give every
/// row an approximate score and a bound on its error (`‖q‖₁ · scale / 2`, plus a margin
/// for rounding); the k-th best lower bound is a threshold no row of the true top-k is
/// under; only the rows whose upper bound reaches it are scored again in f32. Large
/// pools are scanned in parallel, one contiguous part per core.
fn top_k(rows: &Rows<'_>, q: &[f32], k: usize) -> Result<Vec<(f32, usize)>, StoreError> {
    let n = rows.scales.len();
    let k = k.min(rows.success.iter().filter(|s| **s).count());
    if k == 0 {
        return Ok(Vec::new());
    }
    let q1: f32 = q.iter().map(|x| x.abs()).sum();
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    let parts = (n / ROWS_PER_THREAD).clamp(1, cores.min(8));
    let per = n.div_ceil(parts);
    let approx: Vec<f32> = if parts == 1 {
        approximate(rows, q, 0, n)
    } else {
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..parts)
                .map(|p| {
                    let (lo, hi) = ((p * per).min(n), ((p + 1) * per).min(n));
                    scope.spawn(move || approximate(rows, q, lo, hi))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join())
                .collect::<Result<Vec<_>, _>>()
        })
        .map_err(|_| StoreError::Invalid("a search thread failed".into()))?
        .concat()
    };
    // Error bound of row r: quantisation, and f32 rounding in both passes.
    let bound = |r: usize| q1 * rows.scales[r] * 0.5 + 1e-4;
    let mut lower: Vec<f32> = (0..n)
        .map(|r| {
            if rows.success[r] {
                approx[r] - bound(r)
            } else {
                f32::NEG_INFINITY
            }
        })
        .collect();
    let (_, kth, _) = lower.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
    let threshold = *kth;
    let dim = rows.dim;
    let mut best: Vec<(f32, usize)> = (0..n)
        .filter(|&r| rows.success[r] && approx[r] + bound(r) >= threshold)
        .map(|r| (dot(&rows.vectors[r * dim..(r + 1) * dim], q), r))
        .collect();
    best.sort_by(by_score);
    best.truncate(k);
    Ok(best)
}

/// Approximate scores of rows `lo..hi` from their codes.
fn approximate(rows: &Rows<'_>, q: &[f32], lo: usize, hi: usize) -> Vec<f32> {
    let dim = rows.dim;
    rows.codes[lo * dim..hi * dim]
        .chunks_exact(dim)
        .zip(&rows.scales[lo..hi])
        .map(|(c, s)| s * dot_i8(c, q))
        .collect()
}

/// `Σ c_i q_i` in eight lanes.
fn dot_i8(c: &[i8], q: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (cc, cq) = (c.chunks_exact(8), q.chunks_exact(8));
    let tail: f32 = cc
        .remainder()
        .iter()
        .zip(cq.remainder())
        .map(|(x, y)| f32::from(*x) * y)
        .sum();
    for (x, y) in cc.zip(cq) {
        for ((s, x), y) in acc.iter_mut().zip(x).zip(y) {
            *s += f32::from(*x) * y;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The dot product, in eight lanes so that the compiler vectorises it (a plain
/// sequential sum cannot be reordered).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for ((s, x), y) in acc.iter_mut().zip(x).zip(y) {
            *s += x * y;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `v` scaled to length 1, or `None` if it is zero or not finite.
fn unit(v: &[f32]) -> Option<Vec<f32>> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if !norm.is_finite() || norm == 0.0 || v.iter().any(|x| !x.is_finite()) {
        return None;
    }
    Some(v.iter().map(|x| x / norm).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use convoy_proto::{Action, Outcome, Provenance, VehicleId};

    fn info() -> EmbedderInfo {
        EmbedderInfo {
            name: "test".into(),
            dim: 3,
        }
    }

    fn exp(task: TaskKind, description: &str, embedding: [f32; 3]) -> Experience {
        Experience {
            task,
            description: description.into(),
            embedding: embedding.to_vec(),
            human: format!("scene: {description}"),
            response: "#### 1".into(),
            action: Action::Idle,
            outcome: Outcome::Success,
            provenance: Provenance {
                run: "r1".into(),
                episode: 0,
                vehicle: VehicleId::cav(3),
                step: 40,
                backend: "rules".into(),
            },
        }
    }

    fn temp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("convoy-memory-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("memory.redb")
    }

    #[test]
    fn retrieves_the_nearest_of_the_right_pool() {
        let path = temp("nearest");
        let mut s = Store::open(&path, &info(), SceneFormat::Ours).unwrap();
        s.add(&exp(TaskKind::Avoid, "a", [1.0, 0.0, 0.0])).unwrap();
        s.add(&exp(TaskKind::Avoid, "b", [0.0, 1.0, 0.0])).unwrap();
        s.add(&exp(TaskKind::Avoid, "c", [0.7, 0.7, 0.0])).unwrap();
        s.add(&exp(TaskKind::Join, "j", [1.0, 0.0, 0.0])).unwrap();
        let hits = s.search(TaskKind::Avoid, &[0.9, 0.1, 0.0], 2).unwrap();
        let names: Vec<&str> = hits
            .iter()
            .map(|h| h.experience.description.as_str())
            .collect();
        assert_eq!(names, ["a", "c"]);
        assert!(hits[0].score > hits[1].score && hits[0].score <= 1.0);
        let mut failed = exp(TaskKind::Avoid, "crashed", [0.9, 0.1, 0.0]);
        failed.outcome = Outcome::Collision;
        s.add(&failed).unwrap();
        let again = s.search(TaskKind::Avoid, &[0.9, 0.1, 0.0], 4).unwrap();
        assert!(
            again.iter().all(|h| h.experience.description != "crashed") && again.len() == 3,
            "a failure is never an example"
        );
        let join = s.search(TaskKind::Join, &[0.0, 1.0, 0.0], 3).unwrap();
        assert_eq!(join.len(), 1, "only the join pool");
        assert!(s
            .search(TaskKind::Escort, &[1.0, 0.0, 0.0], 3)
            .unwrap()
            .is_empty());
        assert_eq!((s.count(TaskKind::Avoid), s.count(TaskKind::Join)), (4, 1));
    }

    #[test]
    fn the_same_description_replaces_and_everything_survives_reopening() {
        let path = temp("reopen");
        {
            let mut s = Store::open(&path, &info(), SceneFormat::Ours).unwrap();
            let first = s.add(&exp(TaskKind::Avoid, "a", [1.0, 0.0, 0.0])).unwrap();
            let mut again = exp(TaskKind::Avoid, "a", [0.0, 0.0, 1.0]);
            again.action = Action::Left;
            let second = s.add(&again).unwrap();
            assert_eq!((second.id, second.replaced), (first.id, true));
            s.add(&exp(TaskKind::Avoid, "b", [0.0, 1.0, 0.0])).unwrap();
            assert_eq!(s.count(TaskKind::Avoid), 2);
        }
        let s = Store::open(&path, &info(), SceneFormat::Ours).unwrap();
        assert_eq!(s.count(TaskKind::Avoid), 2);
        let hit = &s.search(TaskKind::Avoid, &[0.0, 0.0, 1.0], 1).unwrap()[0];
        assert_eq!(
            (hit.experience.description.as_str(), hit.experience.action),
            ("a", Action::Left)
        );
        let mut s = s;
        let c = s.add(&exp(TaskKind::Avoid, "c", [1.0, 1.0, 0.0])).unwrap();
        assert_eq!(c.id, 2, "ids go on after reopening");
        assert_eq!(s.all(TaskKind::Avoid).unwrap().len(), 3);
    }

    #[test]
    fn another_embedder_format_or_schema_is_refused_clearly() {
        let path = temp("embedder");
        Store::open(&path, &info(), SceneFormat::Ours).unwrap();
        let other = EmbedderInfo {
            name: "minilm".into(),
            dim: 384,
        };
        let e = Store::open(&path, &other, SceneFormat::Ours)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("test embeddings of dimension 3") && e.contains("one store, one embedder"),
            "{e}"
        );
        // A store of the other scene format, and one from before the format's key.
        let e = Store::open(&path, &info(), SceneFormat::Reference)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ours/2 scene text, not reference/1")
                && e.contains("convoy memory seed --profile reference"),
            "{e}"
        );
        let theirs = temp("theirs");
        Store::open(&theirs, &info(), SceneFormat::Reference).unwrap();
        assert_eq!(
            Store::identity_of(&theirs).unwrap(),
            (info(), SceneFormat::Reference)
        );
        assert!(Store::open(&theirs, &info(), SceneFormat::Ours).is_err());
        {
            let db = Database::create(&path).unwrap();
            let tx = db.begin_write().unwrap();
            tx.open_table(META).unwrap().remove("scene_format").unwrap();
            tx.commit().unwrap();
        }
        // A store from before the key holds our first scene text: another version.
        for e in [
            Store::identity_of(&path).unwrap_err(),
            Store::open(&path, &info(), SceneFormat::Ours).unwrap_err(),
        ] {
            assert!(
                e.other_version() && e.to_string().contains("\"ours/1\""),
                "{e}"
            );
        }
        {
            let db = Database::create(&path).unwrap();
            let tx = db.begin_write().unwrap();
            tx.open_table(META)
                .unwrap()
                .insert("scene_format", SceneFormat::Ours.as_str().as_bytes())
                .unwrap();
            tx.commit().unwrap();
        }
        // A scene format of another version (a later build's ours/3).
        let later = temp("later");
        Store::open(&later, &info(), SceneFormat::Ours).unwrap();
        {
            let db = Database::create(&later).unwrap();
            let tx = db.begin_write().unwrap();
            tx.open_table(META)
                .unwrap()
                .insert("scene_format", b"ours/3".as_slice())
                .unwrap();
            tx.commit().unwrap();
        }
        for e in [
            Store::identity_of(&later).unwrap_err(),
            Store::open(&later, &info(), SceneFormat::Ours).unwrap_err(),
        ] {
            assert!(e.other_version(), "{e}");
            let e = e.to_string();
            assert!(
                e.contains(
                    "\"ours/3\", which this build does not read (it writes ours/2 and reference/1)"
                ) && e.contains("`convoy memory seed`"),
                "{e}"
            );
        }
        // A store of another schema version.
        {
            let db = Database::create(&path).unwrap();
            let tx = db.begin_write().unwrap();
            tx.open_table(META)
                .unwrap()
                .insert("schema", 7u32.to_le_bytes().as_slice())
                .unwrap();
            tx.commit().unwrap();
        }
        let e = Store::open(&path, &info(), SceneFormat::Ours)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("schema version 7") && e.contains("export"),
            "{e}"
        );
        assert!(Store::identity_of(&path).unwrap_err().other_version());
        // Not a store at all.
        let junk = temp("junk");
        std::fs::write(&junk, b"not a database at all, just some bytes").unwrap();
        assert!(matches!(
            Store::open(&junk, &info(), SceneFormat::Ours),
            Err(StoreError::Db { .. })
        ));
        assert!(!Store::identity_of(&junk).unwrap_err().other_version());
    }

    #[test]
    fn a_batch_is_one_transaction_with_a_result_each() {
        let path = temp("batch");
        let mut s = Store::open(&path, &info(), SceneFormat::Ours).unwrap();
        s.add(&exp(TaskKind::Avoid, "old", [1.0, 0.0, 0.0]))
            .unwrap();
        let batch = [
            exp(TaskKind::Avoid, "a", [0.0, 1.0, 0.0]),
            exp(TaskKind::Avoid, "x", [0.0, 0.0, 0.0]),
            exp(TaskKind::Avoid, "old", [0.0, 0.0, 1.0]),
            exp(TaskKind::Join, "a", [0.0, 1.0, 0.0]),
            exp(TaskKind::Avoid, "a", [1.0, 1.0, 0.0]),
        ];
        let r = s.add_many(&batch).unwrap();
        let ok: Vec<(u64, bool)> = r
            .iter()
            .filter_map(|r| r.as_ref().ok())
            .map(|a| (a.id, a.replaced))
            .collect();
        assert!(r[1].is_err(), "the zero embedding is refused alone");
        assert_eq!(ok, [(1, false), (0, true), (0, false), (1, true)]);
        assert_eq!((s.count(TaskKind::Avoid), s.count(TaskKind::Join)), (2, 1));
        drop(s);
        let s = Store::open(&path, &info(), SceneFormat::Ours).unwrap();
        let hit = &s.search(TaskKind::Avoid, &[1.0, 1.0, 0.0], 1).unwrap()[0];
        assert_eq!((hit.id, hit.experience.description.as_str()), (1, "a"));
        assert_eq!(s.all(TaskKind::Avoid).unwrap().len(), 2);
    }

    #[test]
    fn the_two_pass_parallel_top_k_is_the_exact_top_k_with_ties_to_the_older() {
        // 9,000 rows of dimension 4, with many exact duplicates (ties).
        let dim = 4;
        let mut x = 0x9E37_79B9_u32;
        let mut vectors = Vec::new();
        for _ in 0..9000 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let v: Vec<f32> = (0..dim)
                .map(|j| ((x >> (j * 8)) % 7) as f32 - 3.0)
                .collect();
            vectors.extend(unit(&v).unwrap_or_else(|| vec![0.5; dim]));
        }
        let mut mirror = Mirror::default();
        for (i, v) in vectors.chunks_exact(dim).enumerate() {
            mirror.push(i as u64, &i.to_string(), v, true);
        }
        let q = unit(&[1.0, -2.0, 0.5, 3.0]).unwrap();
        for k in [1, 3, 32, 9000] {
            let got = top_k(&mirror.rows(dim), &q, k).unwrap();
            let mut all: Vec<(f32, usize)> = vectors
                .chunks_exact(dim)
                .map(|v| dot(v, &q))
                .enumerate()
                .map(|(i, s)| (s, i))
                .collect();
            all.sort_by(by_score);
            all.truncate(k);
            assert_eq!(got, all, "k = {k}");
        }
        assert!(top_k(&mirror.rows(dim), &q, 0).unwrap().is_empty());
        // Realistic dimensions: random unit rows, against a plain f32 scan.
        let dim = 64;
        let mut mirror = Mirror::default();
        let mut rows = Vec::new();
        for i in 0..5000 {
            let v: Vec<f32> = (0..dim)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    (x % 2001) as f32 / 1000.0 - 1.0
                })
                .collect();
            let u = unit(&v).unwrap();
            mirror.push(i, &i.to_string(), &u, i % 10 != 3);
            rows.push(u);
        }
        let q = unit(&rows[17].iter().map(|v| v + 0.01).collect::<Vec<_>>()).unwrap();
        let got = top_k(&mirror.rows(dim), &q, 5).unwrap();
        let mut all: Vec<(f32, usize)> = rows
            .iter()
            .map(|r| dot(r, &q))
            .enumerate()
            .map(|(i, s)| (s, i))
            .collect();
        all.sort_by(by_score);
        all.truncate(5);
        assert_eq!(got, all);
        assert_eq!(got[0].1, 17);
    }

    #[test]
    fn malformed_records_and_queries_are_errors() {
        let path = temp("invalid");
        let mut s = Store::open(&path, &info(), SceneFormat::Ours).unwrap();
        let cases = [
            (exp(TaskKind::Left, "x", [1.0, 0.0, 0.0]), "no pool"),
            (
                exp(TaskKind::Avoid, "x", [0.0, 0.0, 0.0]),
                "zero or not finite",
            ),
            (
                exp(TaskKind::Avoid, "x", [f32::NAN, 1.0, 0.0]),
                "zero or not finite",
            ),
            (
                exp(TaskKind::Avoid, "  ", [1.0, 0.0, 0.0]),
                "empty description",
            ),
        ];
        for (e, needle) in cases {
            let err = s.add(&e).unwrap_err().to_string();
            assert!(err.contains(needle), "{err}");
        }
        let mut long = exp(TaskKind::Avoid, "x", [1.0, 0.0, 0.0]);
        long.embedding.push(1.0);
        assert!(s.add(&long).unwrap_err().to_string().contains("4 values"));
        assert!(s.search(TaskKind::Avoid, &[1.0, 0.0], 3).is_err());
        assert!(s.search(TaskKind::Avoid, &[0.0, 0.0, 0.0], 3).is_err());
        assert_eq!(s.count(TaskKind::Avoid), 0, "nothing bad got in");
    }
}
