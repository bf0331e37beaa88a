//! The durable store. redb (pure Rust, ACID, one file; an acknowledged commit is on
//! disk, so it survives `kill -9`) keeps every experience; the embeddings are mirrored
//! in memory, unit-normalised and contiguous per pool, so that a search is one pass of
//! dot products (exact search, until a benchmark says otherwise).
//!
//! The file records its schema version and the embedder (name and dimension) it was
//! built with; opening it with another embedder, or a schema this build does not know,
//! is refused with a clear error. An experience whose description is already in its
//! pool replaces that one instead of adding a duplicate.

use convoy_proto::{Experience, TaskKind};
use redb::{Database, ReadableTable, TableDefinition};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The schema this build writes and reads.
pub const SCHEMA_VERSION: u32 = 1;

const META: TableDefinition<&str, &[u8]> = TableDefinition::new("meta");

/// Longest description, human message or response kept, bytes.
const TEXT_CAP: usize = 256 * 1024;

/// One of the four pools.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Pool {
    Avoid,
    Join,
    Leave,
    Escort,
}

impl Pool {
    pub const ALL: [Pool; 4] = [Pool::Avoid, Pool::Join, Pool::Leave, Pool::Escort];

    /// The pool of a task; a vehicle that has left has none.
    pub fn of(task: TaskKind) -> Option<Pool> {
        match task {
            TaskKind::Avoid => Some(Pool::Avoid),
            TaskKind::Join => Some(Pool::Join),
            TaskKind::Leave => Some(Pool::Leave),
            TaskKind::Escort => Some(Pool::Escort),
            TaskKind::Left => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Pool::Avoid => "avoid",
            Pool::Join => "join",
            Pool::Leave => "leave",
            Pool::Escort => "escort",
        }
    }

    fn records(self) -> TableDefinition<'static, u64, &'static [u8]> {
        TableDefinition::new(self.name())
    }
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
    #[error("invalid experience: {0}")]
    Invalid(String),
}

/// What an add did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Added {
    pub pool: Pool,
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
    by_description: HashMap<String, usize>,
    next_id: u64,
}

/// The store.
#[derive(Debug)]
pub struct Store {
    path: PathBuf,
    db: Database,
    embedder: EmbedderInfo,
    mirrors: HashMap<Pool, Mirror>,
}

impl Store {
    /// Opens (or creates) the store at `path` for `embedder`.
    pub fn open(path: &Path, embedder: &EmbedderInfo) -> Result<Self, StoreError> {
        let db_err = |e: &dyn std::fmt::Display| StoreError::Db {
            path: path.to_owned(),
            why: e.to_string(),
        };
        if embedder.dim == 0 {
            return Err(StoreError::Invalid("an embedder of dimension 0".into()));
        }
        let db = Database::create(path).map_err(|e| db_err(&e))?;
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
                }
            }
            for pool in Pool::ALL {
                tx.open_table(pool.records()).map_err(|e| db_err(&e))?;
            }
        }
        tx.commit().map_err(|e| db_err(&e))?;

        let mut store = Self {
            path: path.to_owned(),
            db,
            embedder: embedder.clone(),
            mirrors: HashMap::new(),
        };
        store.load_mirrors()?;
        Ok(store)
    }

    fn db_err(&self, e: &dyn std::fmt::Display) -> StoreError {
        StoreError::Db {
            path: self.path.clone(),
            why: e.to_string(),
        }
    }

    fn load_mirrors(&mut self) -> Result<(), StoreError> {
        let tx = self.db.begin_read().map_err(|e| self.db_err(&e))?;
        for pool in Pool::ALL {
            let table = tx.open_table(pool.records()).map_err(|e| self.db_err(&e))?;
            let mut mirror = Mirror::default();
            for row in table.iter().map_err(|e| self.db_err(&e))? {
                let (k, v) = row.map_err(|e| self.db_err(&e))?;
                let id = k.value();
                let exp: Experience = postcard::from_bytes(v.value())
                    .map_err(|e| self.db_err(&format!("record {} of {}: {e}", id, pool.name())))?;
                let unit = unit(&exp.embedding)
                    .ok_or_else(|| self.db_err(&format!("record {id} has a zero embedding")))?;
                mirror
                    .by_description
                    .insert(exp.description.clone(), mirror.ids.len());
                mirror.ids.push(id);
                mirror.vectors.extend(unit);
                mirror.next_id = mirror.next_id.max(id + 1);
            }
            self.mirrors.insert(pool, mirror);
        }
        Ok(())
    }

    pub fn embedder(&self) -> &EmbedderInfo {
        &self.embedder
    }

    /// Checks `exp` against the store: a task with a pool, an embedding of the store's
    /// dimension with finite, not all zero values, an action, texts within bounds.
    pub fn validate(&self, exp: &Experience) -> Result<Pool, StoreError> {
        let bad = |s: String| Err(StoreError::Invalid(s));
        let Some(pool) = Pool::of(exp.task) else {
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
        let pool = self.validate(exp)?;
        let bytes = postcard::to_allocvec(exp).map_err(|e| StoreError::Invalid(e.to_string()))?;
        let mirror = self.mirrors.entry(pool).or_default();
        let existing = mirror.by_description.get(&exp.description).copied();
        let id = existing.map_or(mirror.next_id, |i| mirror.ids[i]);
        let tx = self.db.begin_write().map_err(|e| self.db_err(&e))?;
        {
            let mut table = tx.open_table(pool.records()).map_err(|e| self.db_err(&e))?;
            table
                .insert(id, bytes.as_slice())
                .map_err(|e| self.db_err(&e))?;
        }
        tx.commit().map_err(|e| self.db_err(&e))?;
        // Only once it is on disk does the mirror change.
        let dim = self.embedder.dim as usize;
        let unit = unit(&exp.embedding).unwrap_or_default();
        let mirror = self.mirrors.entry(pool).or_default();
        match existing {
            Some(i) => mirror.vectors[i * dim..(i + 1) * dim].copy_from_slice(&unit),
            None => {
                mirror
                    .by_description
                    .insert(exp.description.clone(), mirror.ids.len());
                mirror.ids.push(id);
                mirror.vectors.extend(unit);
                mirror.next_id = id + 1;
            }
        }
        Ok(Added {
            pool,
            id,
            replaced: existing.is_some(),
        })
    }

    /// Experiences in `pool`.
    pub fn count(&self, pool: Pool) -> usize {
        self.mirrors.get(&pool).map_or(0, |m| m.ids.len())
    }

    /// The `k` experiences of `pool` most similar to `query` (cosine), best first; ties
    /// go to the older experience.
    pub fn search(&self, pool: Pool, query: &[f32], k: usize) -> Result<Vec<Hit>, StoreError> {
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
        let mut scored: Vec<(f32, usize)> = mirror
            .vectors
            .chunks_exact(dim)
            .map(|v| v.iter().zip(&q).map(|(a, b)| a * b).sum::<f32>())
            .enumerate()
            .map(|(i, s)| (s, i))
            .collect();
        let k = k.min(scored.len());
        if k == 0 {
            return Ok(Vec::new());
        }
        let by_score = |a: &(f32, usize), b: &(f32, usize)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
        scored.select_nth_unstable_by(k - 1, by_score);
        scored.truncate(k);
        scored.sort_by(by_score);
        let tx = self.db.begin_read().map_err(|e| self.db_err(&e))?;
        let table = tx.open_table(pool.records()).map_err(|e| self.db_err(&e))?;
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
    pub fn all(&self, pool: Pool) -> Result<Vec<Experience>, StoreError> {
        let tx = self.db.begin_read().map_err(|e| self.db_err(&e))?;
        let table = tx.open_table(pool.records()).map_err(|e| self.db_err(&e))?;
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

fn u32_of(b: &[u8]) -> Option<u32> {
    Some(u32::from_le_bytes(b.try_into().ok()?))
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
        let mut s = Store::open(&path, &info()).unwrap();
        s.add(&exp(TaskKind::Avoid, "a", [1.0, 0.0, 0.0])).unwrap();
        s.add(&exp(TaskKind::Avoid, "b", [0.0, 1.0, 0.0])).unwrap();
        s.add(&exp(TaskKind::Avoid, "c", [0.7, 0.7, 0.0])).unwrap();
        s.add(&exp(TaskKind::Join, "j", [1.0, 0.0, 0.0])).unwrap();
        let hits = s.search(Pool::Avoid, &[0.9, 0.1, 0.0], 2).unwrap();
        let names: Vec<&str> = hits
            .iter()
            .map(|h| h.experience.description.as_str())
            .collect();
        assert_eq!(names, ["a", "c"]);
        assert!(hits[0].score > hits[1].score && hits[0].score <= 1.0);
        let join = s.search(Pool::Join, &[0.0, 1.0, 0.0], 3).unwrap();
        assert_eq!(join.len(), 1, "only the join pool");
        assert!(s
            .search(Pool::Escort, &[1.0, 0.0, 0.0], 3)
            .unwrap()
            .is_empty());
        assert_eq!((s.count(Pool::Avoid), s.count(Pool::Join)), (3, 1));
    }

    #[test]
    fn the_same_description_replaces_and_everything_survives_reopening() {
        let path = temp("reopen");
        {
            let mut s = Store::open(&path, &info()).unwrap();
            let first = s.add(&exp(TaskKind::Avoid, "a", [1.0, 0.0, 0.0])).unwrap();
            let mut again = exp(TaskKind::Avoid, "a", [0.0, 0.0, 1.0]);
            again.action = Action::Left;
            let second = s.add(&again).unwrap();
            assert_eq!((second.id, second.replaced), (first.id, true));
            s.add(&exp(TaskKind::Avoid, "b", [0.0, 1.0, 0.0])).unwrap();
            assert_eq!(s.count(Pool::Avoid), 2);
        }
        let s = Store::open(&path, &info()).unwrap();
        assert_eq!(s.count(Pool::Avoid), 2);
        let hit = &s.search(Pool::Avoid, &[0.0, 0.0, 1.0], 1).unwrap()[0];
        assert_eq!(
            (hit.experience.description.as_str(), hit.experience.action),
            ("a", Action::Left)
        );
        let mut s = s;
        let c = s.add(&exp(TaskKind::Avoid, "c", [1.0, 1.0, 0.0])).unwrap();
        assert_eq!(c.id, 2, "ids go on after reopening");
        assert_eq!(s.all(Pool::Avoid).unwrap().len(), 3);
    }

    #[test]
    fn another_embedder_or_schema_is_refused_clearly() {
        let path = temp("embedder");
        Store::open(&path, &info()).unwrap();
        let other = EmbedderInfo {
            name: "minilm".into(),
            dim: 384,
        };
        let e = Store::open(&path, &other).unwrap_err().to_string();
        assert!(
            e.contains("test embeddings of dimension 3") && e.contains("one store, one embedder"),
            "{e}"
        );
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
        let e = Store::open(&path, &info()).unwrap_err().to_string();
        assert!(
            e.contains("schema version 7") && e.contains("export"),
            "{e}"
        );
        // Not a store at all.
        let junk = temp("junk");
        std::fs::write(&junk, b"not a database at all, just some bytes").unwrap();
        assert!(matches!(
            Store::open(&junk, &info()),
            Err(StoreError::Db { .. })
        ));
    }

    #[test]
    fn malformed_records_and_queries_are_errors() {
        let path = temp("invalid");
        let mut s = Store::open(&path, &info()).unwrap();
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
        assert!(s.search(Pool::Avoid, &[1.0, 0.0], 3).is_err());
        assert!(s.search(Pool::Avoid, &[0.0, 0.0, 0.0], 3).is_err());
        assert_eq!(s.count(Pool::Avoid), 0, "nothing bad got in");
    }
}
