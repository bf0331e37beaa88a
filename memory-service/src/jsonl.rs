//! A store as JSON lines, for backups, sharing and hand-made examples: a header line
//! naming the schema, the embedder and the scene format, then one [`Experience`] per
//! line, pool by pool, oldest first.
//!
//! Import is hostile-input parsing: every line is parsed and validated on its own, a
//! bad one is reported with its line number and skipped, the good ones are added in
//! durable batches. A line without an embedding, or a file written with another
//! embedder, has its description embedded again by the store's embedder. The lines after
//! a header of another scene format are refused: a store holds one. A run's
//! `writeback.jsonl` has the same header without schema or embedder
//! ([`MemoryFileHeader::writeback`]): its lines are embedded on import.

use crate::embed::Embedder;
use crate::store::{Store, SCHEMA_VERSION};
use convoy_proto::{Experience, MemoryFileHeader, MemoryFileInfo, SceneFormat, TaskKind};
use std::io::{BufRead, Write};

/// Experiences added per transaction on import.
const BATCH: usize = 512;
/// Longest line read, bytes (a record is a few KiB).
const MAX_LINE: usize = 1024 * 1024;

/// Why an export or import stopped.
#[derive(Debug, thiserror::Error)]
pub enum JsonlError {
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
}

/// Writes every experience of `store` to `out`; returns how many.
pub fn export(store: &Store, out: &mut dyn Write) -> Result<u64, JsonlError> {
    let info = store.embedder();
    let header = MemoryFileHeader {
        convoy_memory: MemoryFileInfo {
            schema: SCHEMA_VERSION,
            embedder: info.name.clone(),
            dim: info.dim,
            scene_format: Some(store.format().as_str().to_owned()),
        },
    };
    serde_json::to_writer(&mut *out, &header).map_err(std::io::Error::other)?;
    out.write_all(b"\n")?;
    let mut n = 0;
    for pool in TaskKind::TASKS {
        for exp in store.all(pool)? {
            serde_json::to_writer(&mut *out, &exp).map_err(std::io::Error::other)?;
            out.write_all(b"\n")?;
            n += 1;
        }
    }
    out.flush()?;
    Ok(n)
}

/// The scene format a file's first line, if it is a header, names (a header without
/// one: [`SceneFormat::UNKEYED`]); `None` when the first line is no header or names a
/// format this build does not know. Reads one line.
pub fn header_format(input: &mut dyn BufRead) -> std::io::Result<Option<SceneFormat>> {
    let mut buf = Vec::new();
    std::io::Read::take(&mut *input, MAX_LINE as u64).read_until(b'\n', &mut buf)?;
    let Ok(text) = std::str::from_utf8(&buf) else {
        return Ok(None);
    };
    let Ok(h) =
        serde_json::from_str::<MemoryFileHeader>(text.trim_start_matches('\u{feff}').trim())
    else {
        return Ok(None);
    };
    Ok(SceneFormat::parse(
        h.convoy_memory
            .scene_format
            .as_deref()
            .unwrap_or(SceneFormat::UNKEYED),
    ))
}

/// What an import did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ImportReport {
    pub added: u64,
    pub replaced: u64,
    /// `(line number, why)` of every line not imported.
    pub bad: Vec<(u64, String)>,
    /// Lines whose description was embedded again.
    pub embedded: u64,
}

/// Imports `input` into `store`. `embedder` embeds lines that need it; without one they
/// are reported bad.
pub fn import(
    store: &mut Store,
    mut embedder: Option<&mut dyn Embedder>,
    input: &mut dyn BufRead,
) -> Result<ImportReport, JsonlError> {
    let mut report = ImportReport::default();
    let mut pending: Vec<(u64, Experience, bool)> = Vec::new();
    let mut foreign = false;
    // Why the lines under the last header are refused (another scene format).
    let mut refused: Option<String> = None;
    let mut line_no = 0u64;
    let mut buf = Vec::new();
    loop {
        buf.clear();
        let n =
            std::io::Read::take(&mut *input, MAX_LINE as u64 + 1).read_until(b'\n', &mut buf)?;
        if n == 0 {
            break;
        }
        line_no += 1;
        if buf.len() > MAX_LINE && !buf.ends_with(b"\n") {
            report
                .bad
                .push((line_no, format!("a line over {MAX_LINE} bytes")));
            skip_line(input)?;
            continue;
        }
        let text = match std::str::from_utf8(&buf) {
            Ok(t) => t.trim_start_matches('\u{feff}').trim(),
            Err(_) => {
                report.bad.push((line_no, "not UTF-8".into()));
                continue;
            }
        };
        if text.is_empty() {
            continue;
        }
        // A header (first, or starting a concatenated export) says whose embeddings
        // the lines after it carry.
        if text.starts_with("{\"convoy_memory\"") {
            match serde_json::from_str::<MemoryFileHeader>(text) {
                Ok(h) => {
                    let info = store.embedder();
                    foreign =
                        h.convoy_memory.embedder != info.name || h.convoy_memory.dim != info.dim;
                    // A write-back file's lines carry no embeddings: nothing to say.
                    if foreign && !h.convoy_memory.embedder.is_empty() {
                        tracing::info!(
                            file = %h.convoy_memory.embedder,
                            store = %info.name,
                            "the file's embeddings are another embedder's: embedding again"
                        );
                    }
                    let format = h
                        .convoy_memory
                        .scene_format
                        .as_deref()
                        .unwrap_or(SceneFormat::UNKEYED);
                    refused = match SceneFormat::parse(format) {
                        Some(f) if f == store.format() => None,
                        Some(f) => Some(format!(
                            "under a header of the {f} scene text; the store's is {}: one store, one scene format",
                            store.format()
                        )),
                        None => Some(format!(
                            "under a header of an unknown scene format {format:?}"
                        )),
                    };
                    if h.convoy_memory.schema != SCHEMA_VERSION && h.convoy_memory.schema != 0 {
                        tracing::warn!(
                            file = h.convoy_memory.schema,
                            this = SCHEMA_VERSION,
                            "the file was exported by another schema version: every line is checked"
                        );
                    }
                }
                Err(e) => report
                    .bad
                    .push((line_no, format!("a malformed header: {e}"))),
            }
            continue;
        }
        if let Some(why) = &refused {
            report.bad.push((line_no, why.clone()));
            continue;
        }
        let exp: Experience = match serde_json::from_str(text) {
            Ok(e) => e,
            Err(e) => {
                report
                    .bad
                    .push((line_no, format!("not an experience: {e}")));
                continue;
            }
        };
        let embed = foreign || exp.embedding.is_empty();
        pending.push((line_no, exp, embed));
        if pending.len() >= BATCH {
            let e: Option<&mut dyn Embedder> = match embedder {
                Some(ref mut e) => Some(&mut **e),
                None => None,
            };
            flush(store, e, &mut pending, &mut report)?;
        }
    }
    flush(store, embedder, &mut pending, &mut report)?;
    Ok(report)
}

/// Reads and drops the rest of a line, a buffer at a time.
fn skip_line(input: &mut dyn BufRead) -> std::io::Result<()> {
    loop {
        let (done, used) = {
            let available = input.fill_buf()?;
            if available.is_empty() {
                return Ok(());
            }
            match available.iter().position(|b| *b == b'\n') {
                Some(i) => (true, i + 1),
                None => (false, available.len()),
            }
        };
        input.consume(used);
        if done {
            return Ok(());
        }
    }
}

fn flush(
    store: &mut Store,
    embedder: Option<&mut dyn Embedder>,
    pending: &mut Vec<(u64, Experience, bool)>,
    report: &mut ImportReport,
) -> Result<(), JsonlError> {
    if pending.is_empty() {
        return Ok(());
    }
    let mut lines = Vec::with_capacity(pending.len());
    let mut batch = Vec::with_capacity(pending.len());
    let need: Vec<usize> = (0..pending.len()).filter(|&i| pending[i].2).collect();
    let mut vectors: Vec<Option<Vec<f32>>> = vec![None; pending.len()];
    if !need.is_empty() {
        match embedder {
            None => {
                for &i in &need {
                    report.bad.push((
                        pending[i].0,
                        "needs embedding and no embedder is loaded".into(),
                    ));
                }
            }
            Some(e) => {
                let texts: Vec<&str> = need
                    .iter()
                    .map(|&i| pending[i].1.description.as_str())
                    .collect();
                match e.embed(&texts) {
                    Ok(vs) if vs.len() == need.len() => {
                        for (&i, v) in need.iter().zip(vs) {
                            vectors[i] = Some(v);
                        }
                    }
                    Ok(_) => {
                        for &i in &need {
                            report
                                .bad
                                .push((pending[i].0, "the embedder gave too few vectors".into()));
                        }
                    }
                    Err(err) => {
                        for &i in &need {
                            report.bad.push((pending[i].0, err.to_string()));
                        }
                    }
                }
            }
        }
    }
    for (i, (line, mut exp, embed)) in pending.drain(..).enumerate() {
        if embed {
            match vectors[i].take() {
                Some(v) => {
                    exp.embedding = v;
                    report.embedded += 1;
                }
                None => continue,
            }
        }
        lines.push(line);
        batch.push(exp);
    }
    for (line, r) in lines.into_iter().zip(store.add_many(&batch)?) {
        match r {
            Ok(a) if a.replaced => report.replaced += 1,
            Ok(_) => report.added += 1,
            Err(e) => report.bad.push((line, e.to_string())),
        }
    }
    report.bad.sort_by_key(|b| b.0);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::EmbedderInfo;
    use convoy_proto::{Action, Outcome, Provenance, TaskKind, VehicleId};

    fn info() -> EmbedderInfo {
        EmbedderInfo {
            name: "test".into(),
            dim: 3,
        }
    }

    /// An import without `--scene-format` creates the store its file's header names.
    #[test]
    fn the_header_says_which_scene_text_a_file_holds() {
        let format = |text: &str| header_format(&mut text.as_bytes()).unwrap();
        let header = |f: &str| {
            format!(
                "{{\"convoy_memory\":{{\"schema\":1,\"embedder\":\"e\",\"dim\":3,\"scene_format\":\"{f}\"}}}}\n{{}}\n"
            )
        };
        assert_eq!(format(&header("reference/1")), Some(SceneFormat::Reference));
        assert_eq!(format(&header("ours/2")), Some(SceneFormat::Ours));
        // Before the key, or a format of another build: none this build can create.
        assert_eq!(format(&header("ours/1")), None);
        assert_eq!(
            format("{\"convoy_memory\":{\"schema\":1,\"embedder\":\"e\",\"dim\":3}}\n"),
            None
        );
        assert_eq!(format("{\"task\":\"avoid\"}\n"), None);
        assert_eq!(format(""), None);
        assert_eq!(format("\u{feff}not json"), None);
    }

    fn exp(task: TaskKind, description: &str, embedding: [f32; 3]) -> Experience {
        Experience {
            task,
            description: description.into(),
            embedding: embedding.to_vec(),
            human: format!("{description}\nWhich action do you take?"),
            response: "Free ahead, \"quoted\" and ünïcode.\n#### 3".into(),
            action: Action::Accelerate,
            outcome: Outcome::Success,
            provenance: Provenance {
                run: "r".into(),
                episode: 2,
                vehicle: VehicleId::cav(5),
                step: 120,
                backend: "local".into(),
            },
        }
    }

    fn temp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("convoy-jsonl-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("m.redb")
    }

    /// Embeds by counting three letters: enough to give every text a vector.
    struct Letters;
    impl Embedder for Letters {
        fn info(&self) -> EmbedderInfo {
            info()
        }
        fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, crate::EmbedError> {
            Ok(texts
                .iter()
                .map(|t| {
                    ['a', 'e', 'o']
                        .iter()
                        .map(|c| 1.0 + t.matches(*c).count() as f32)
                        .collect()
                })
                .collect())
        }
    }

    #[test]
    fn export_then_import_round_trips() {
        let mut a = Store::open(&temp("a"), &info(), SceneFormat::Ours).unwrap();
        let originals = [
            exp(TaskKind::Avoid, "one", [1.0, 0.0, 0.0]),
            exp(TaskKind::Avoid, "two", [0.0, 1.0, 0.0]),
            exp(TaskKind::Escort, "three", [0.0, 0.5, 0.5]),
        ];
        for e in &originals {
            a.add(e).unwrap();
        }
        let mut text = Vec::new();
        assert_eq!(export(&a, &mut text).unwrap(), 3);
        let mut b = Store::open(&temp("b"), &info(), SceneFormat::Ours).unwrap();
        let report = import(&mut b, None, &mut text.as_slice()).unwrap();
        assert_eq!((report.added, report.replaced, report.embedded), (3, 0, 0));
        assert!(report.bad.is_empty(), "{:?}", report.bad);
        for pool in TaskKind::TASKS {
            assert_eq!(
                a.all(pool).unwrap(),
                b.all(pool).unwrap(),
                "{}",
                pool.as_str()
            );
        }
        // Importing again updates in place.
        let again = import(&mut b, None, &mut text.as_slice()).unwrap();
        assert_eq!((again.added, again.replaced), (0, 3));
        // A store of the reference's scene text takes none of them, each line said why.
        let mut theirs = Store::open(&temp("theirs"), &info(), SceneFormat::Reference).unwrap();
        let r = import(&mut theirs, None, &mut text.as_slice()).unwrap();
        assert_eq!(r.added, 0);
        assert_eq!(r.bad.iter().map(|b| b.0).collect::<Vec<_>>(), [2, 3, 4]);
        assert!(
            r.bad[0]
                .1
                .contains("ours/2 scene text; the store's is reference/1"),
            "{:?}",
            r.bad
        );
        // An export from before the format's key holds our first scene text, which no
        // store of this build takes; an unknown format is refused too.
        let old = String::from_utf8(text.clone())
            .unwrap()
            .replace(",\"scene_format\":\"ours/2\"", "");
        assert!(!old.contains("scene_format"), "{old}");
        for store in [&mut theirs, &mut b] {
            let r = import(store, None, &mut old.as_bytes()).unwrap();
            assert!(
                r.added + r.replaced == 0
                    && r.bad.len() == 3
                    && r.bad[0].1.contains("unknown scene format \"ours/1\""),
                "{:?}",
                r.bad
            );
        }
        let unknown = String::from_utf8(text).unwrap().replace("ours/2", "mine/7");
        let r = import(&mut b, None, &mut unknown.as_bytes()).unwrap();
        assert!(
            r.bad.len() == 3 && r.bad[0].1.contains("\"mine/7\""),
            "{:?}",
            r.bad
        );
    }

    #[test]
    fn bad_lines_are_reported_and_the_good_ones_added() {
        let mut s = Store::open(&temp("bad"), &info(), SceneFormat::Ours).unwrap();
        let good = serde_json::to_string(&exp(TaskKind::Avoid, "good", [1.0, 2.0, 3.0])).unwrap();
        let wrong_dim = good.replace("[1.0,2.0,3.0]", "[1.0,2.0]");
        let no_pool = good
            .replace("\"Avoid\"", "\"Left\"")
            .replace("good", "nopool");
        let unembedded = serde_json::to_string(&exp(TaskKind::Join, "to embed", [0.0; 3]))
            .unwrap()
            .replace(",\"embedding\":[0.0,0.0,0.0]", "");
        assert!(!unembedded.contains("embedding"), "{unembedded}");
        let input = format!("{good}\nnot json at all\n\n{wrong_dim}\n{{\"task\":\"Avoid\"}}\n{no_pool}\n{unembedded}\n");
        // Without an embedder the line that needs one is refused too.
        let r = import(&mut s, None, &mut input.as_bytes()).unwrap();
        let lines: Vec<u64> = r.bad.iter().map(|b| b.0).collect();
        assert_eq!(r.added, 1);
        assert_eq!(lines, [2, 4, 5, 6, 7], "{:?}", r.bad);
        assert!(r.bad[1].1.contains("2 values"), "{:?}", r.bad[1]);
        assert!(r.bad[4].1.contains("embedder"), "{:?}", r.bad[4]);
        // With one, it is embedded and added.
        let r = import(&mut s, Some(&mut Letters), &mut input.as_bytes()).unwrap();
        assert_eq!((r.added, r.replaced, r.embedded), (1, 1, 1));
        assert_eq!(s.count(TaskKind::Join), 1);
    }

    #[test]
    fn an_overlong_line_is_skipped_without_buffering_it_and_a_bom_is_ignored() {
        let mut s = Store::open(&temp("long"), &info(), SceneFormat::Ours).unwrap();
        let good = serde_json::to_string(&exp(TaskKind::Avoid, "good", [1.0, 2.0, 3.0])).unwrap();
        let header = "\u{feff}{\"convoy_memory\":{\"schema\":1,\"embedder\":\"test\",\"dim\":3,\"scene_format\":\"ours/2\"}}";
        let long = "x".repeat(3 * MAX_LINE);
        let input = format!("{header}\n{long}\n{good}\n");
        let r = import(
            &mut s,
            None,
            &mut std::io::BufReader::with_capacity(4096, input.as_bytes()),
        )
        .unwrap();
        assert_eq!(r.added, 1, "{:?}", r.bad);
        assert_eq!(r.bad.len(), 1);
        assert_eq!(r.bad[0].0, 2);
    }

    #[test]
    fn a_runs_writeback_file_goes_into_a_store_of_its_scene_format_only() {
        // As the coordinator writes it: the header, then experiences without embeddings.
        let header =
            serde_json::to_string(&MemoryFileHeader::writeback(SceneFormat::Reference)).unwrap();
        assert_eq!(
            header,
            r#"{"convoy_memory":{"schema":0,"embedder":"","dim":0,"scene_format":"reference/1"}}"#
        );
        let e = exp(TaskKind::Avoid, "their scene", [0.0; 3]);
        let line = serde_json::to_string(&convoy_proto::NewExperience {
            task: e.task,
            description: e.description,
            human: e.human,
            response: e.response,
            action: e.action,
            outcome: e.outcome,
            provenance: e.provenance,
        })
        .unwrap();
        let input = format!("{header}\n{line}\n");
        let mut ours = Store::open(&temp("wb-ours"), &info(), SceneFormat::Ours).unwrap();
        let r = import(&mut ours, Some(&mut Letters), &mut input.as_bytes()).unwrap();
        assert_eq!(r.added, 0);
        assert!(r.bad[0].1.contains("reference/1 scene text"), "{:?}", r.bad);
        let mut theirs = Store::open(&temp("wb-theirs"), &info(), SceneFormat::Reference).unwrap();
        let r = import(&mut theirs, Some(&mut Letters), &mut input.as_bytes()).unwrap();
        assert_eq!((r.added, r.embedded), (1, 1), "{:?}", r.bad);
    }

    #[test]
    fn a_file_of_another_embedder_is_embedded_again() {
        let mut s = Store::open(&temp("foreign"), &info(), SceneFormat::Ours).unwrap();
        let header =
            "{\"convoy_memory\":{\"schema\":1,\"embedder\":\"other\",\"dim\":3,\"scene_format\":\"ours/2\"}}";
        let line = serde_json::to_string(&exp(TaskKind::Avoid, "aaa", [0.0, 0.0, 1.0])).unwrap();
        let input = format!("{header}\n{line}\n");
        let r = import(&mut s, Some(&mut Letters), &mut input.as_bytes()).unwrap();
        assert_eq!((r.added, r.embedded), (1, 1));
        let stored = &s.all(TaskKind::Avoid).unwrap()[0];
        assert_eq!(stored.embedding, vec![4.0, 1.0, 1.0]);
    }
}
