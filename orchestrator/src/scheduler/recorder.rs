//! Records every stream of a study into its directory as JSON Lines, one file per session and
//! stream: `recordings/sessions/<session>/<stream>.jsonl` (each line the message as it was
//! published, envelope included; each transition once, resends dropped), the learner's under `recordings/learner/<agent>/` (policy
//! frames as their JSON headers). One line of pandas or polars loads a file:
//! `pd.read_json(path, lines=True)`, `pl.read_ndjson(path)`.
//!
//! Writes are buffered and flushed every half second; a killed orchestrator can leave a torn
//! last line, which the next start cuts off. What is published while no orchestrator runs, or
//! was received and not yet written when one was killed, is not heard live; each start is logged
//! in `recordings/starts.jsonl`, so that a gap shows. For transitions, which the cross-subject
//! jobs train on, the gap is filled: a worker keeps its session's transitions until released,
//! and the orchestrator asks for them when the session ends ([`Recorder::fill_in`]); a start
//! reads back which transitions the directory already holds, so each is recorded once.

use std::collections::HashMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, sync_channel};
use std::time::{Duration, Instant};

use zenoh::Wait as _;

use blendlab_core::study_dir::recordings::read_lines;
use blendlab_core::wire::keyspace::Stream;
use blendlab_core::wire::protocol::{self, StudyKeys, valid_id};

/// Files open at once; a flood of made-up session ids cannot exhaust descriptors.
const MAX_OPEN_FILES: usize = 512;
/// Largest message recorded (a policy frame is reduced to its header first).
const MAX_LINE_BYTES: usize = 64 * 1024;

pub struct Recorder {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    writer: Option<std::thread::JoinHandle<()>>,
    to_writer: SyncSender<Message>,
    pub dropped: Arc<AtomicU64>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder").field("dropped", &self.dropped).finish_non_exhaustive()
    }
}

enum Message {
    Sample(String, Vec<u8>),
    /// Write out everything before it, then answer.
    Flush(SyncSender<()>),
    Stop,
}

/// How long a fill-in waits for the writer to have written it.
const FILL_IN_WRITTEN_WITHIN: Duration = Duration::from_secs(30);

impl Recorder {
    pub fn start(session: &zenoh::Session, study: &str, dir: &Path) -> Result<Self, String> {
        let keys = StudyKeys::new(study).map_err(|e| e.to_string())?;
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        repair_torn_lines(dir);
        let starts = dir.join("starts.jsonl");
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&starts)
            .map_err(|e| format!("{}: {e}", starts.display()))?;
        let _ = writeln!(log, "{}", serde_json::json!({"t_unix_s": blendlab_core::wire::time::unix_now_s()}));
        let (tx, rx) = sync_channel::<Message>(1 << 16);
        let dropped = Arc::new(AtomicU64::new(0));
        let subscriber = {
            let (tx, dropped) = (tx.clone(), dropped.clone());
            session
                .declare_subscriber(keys.everything())
                .callback(move |sample| {
                    let message =
                        Message::Sample(sample.key_expr().to_string(), sample.payload().to_bytes().into_owned());
                    if tx.try_send(message).is_err() {
                        dropped.fetch_add(1, Ordering::Relaxed);
                    }
                })
                .wait()
                .map_err(|e| format!("subscribing to the study's streams: {e}"))?
        };
        let (dir, study, dropped_w) = (dir.to_path_buf(), study.to_string(), dropped.clone());
        let writer = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || write_loop(&dir, &study, &rx, &dropped_w))
            .map_err(|e| e.to_string())?;
        Ok(Self { _subscriber: subscriber, writer: Some(writer), to_writer: tx, dropped })
    }

    /// Records `transitions` (messages as published on `key`) that were not heard live; those
    /// already recorded are skipped. Returns once they are written to the files.
    pub fn fill_in(&self, key: &str, transitions: Vec<String>) -> Result<(), String> {
        for line in transitions {
            self.to_writer.send(Message::Sample(key.to_string(), line.into_bytes())).map_err(|_| "recorder stopped")?;
        }
        let (ack, written) = sync_channel(1);
        self.to_writer.send(Message::Flush(ack)).map_err(|_| "recorder stopped")?;
        written.recv_timeout(FILL_IN_WRITTEN_WITHIN).map_err(|_| "the recorder did not write the fill-in".to_string())
    }

    /// Flushes everything received and closes the files.
    pub fn finish(mut self) {
        let _ = self.to_writer.send(Message::Stop);
        if let Some(w) = self.writer.take() {
            let _ = w.join();
        }
    }
}

/// Where a message goes and the line it becomes; `None`: nowhere (what is not a study stream, a
/// malformed message: a recorder records, it does not judge; a transition already recorded,
/// resent by a station that had not heard its acknowledgement, is recorded once).
fn route(
    dir: &Path,
    keys: &StudyKeys,
    key: &str,
    payload: &[u8],
    seen: &mut protocol::SeqTracker,
) -> Option<(PathBuf, Vec<u8>)> {
    let study = keys.study();
    let parsed = keys.parse(key)?;
    let (id, leaf) = (parsed.id?, parsed.stream.leaf());
    if Stream::station_streams().any(|s| s == parsed.stream) {
        if payload.len() > MAX_LINE_BYTES {
            return None;
        }
        let envelope: Envelope = serde_json::from_slice(payload).ok()?;
        let session = Some(envelope.session.as_ref()).filter(|s| valid_id(s))?;
        if parsed.stream == Stream::Transition && !seen.accept(id, session, envelope.seq?) {
            return None;
        }
        let path = dir.join("sessions").join(session).join(format!("{leaf}.jsonl"));
        return Some((path, as_line(payload)?));
    }
    match parsed.stream {
        Stream::Policy => {
            let (header, _) = protocol::decode_policy(study, payload).ok()?;
            Some((dir.join("learner").join(id).join("policy.jsonl"), serde_json::to_vec(&header).ok()?))
        }
        Stream::LearnerStatus | Stream::Register if payload.len() <= MAX_LINE_BYTES => {
            serde_json::from_slice::<serde::de::IgnoredAny>(payload).ok()?;
            Some((dir.join("learner").join(id).join(format!("{leaf}.jsonl")), as_line(payload)?))
        }
        _ => None,
    }
}

/// What the recorder reads of a station's message: where it belongs. Every other field is
/// skipped, not built (the recorder sees every message of a study: building each as a
/// `serde_json::Value` and writing it out again was most of the orchestrator's CPU).
#[derive(serde::Deserialize)]
struct Envelope<'a> {
    #[serde(borrow)]
    session: std::borrow::Cow<'a, str>,
    seq: Option<u64>,
}

/// A valid JSON message as one line: the bytes as published when they hold no line break (a
/// compact message never does), else the message written out again compactly.
fn as_line(payload: &[u8]) -> Option<Vec<u8>> {
    if payload.iter().any(|&b| b == b'\n' || b == b'\r') {
        let value: serde_json::Value = serde_json::from_slice(payload).ok()?;
        return serde_json::to_vec(&value).ok();
    }
    Some(payload.to_vec())
}

fn write_loop(dir: &Path, study: &str, rx: &Receiver<Message>, dropped: &AtomicU64) {
    // A study without a valid id has no keys to record (its sessions never start).
    let Ok(keys) = StudyKeys::new(study) else { return };
    let mut files: HashMap<PathBuf, std::io::BufWriter<std::fs::File>> = HashMap::new();
    let mut last_flush = Instant::now();
    let mut seen = transitions_on_disk(dir);
    loop {
        let message = rx.recv_timeout(Duration::from_millis(100));
        match message {
            Ok(Message::Flush(ack)) => {
                for f in files.values_mut() {
                    let _ = f.flush();
                }
                let _ = ack.send(());
            }
            Ok(Message::Sample(key, payload)) => {
                let Some((path, mut line)) = route(dir, &keys, &key, &payload, &mut seen) else { continue };
                if !files.contains_key(&path) {
                    if files.len() >= MAX_OPEN_FILES {
                        dropped.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    let opened = path
                        .parent()
                        .map(std::fs::create_dir_all)
                        .transpose()
                        .and_then(|_| std::fs::OpenOptions::new().create(true).append(true).open(&path));
                    match opened {
                        Ok(f) => {
                            files.insert(path.clone(), std::io::BufWriter::new(f));
                        }
                        Err(e) => {
                            tracing::warn!("recorder: {}: {e}", path.display());
                            dropped.fetch_add(1, Ordering::Relaxed);
                            continue;
                        }
                    }
                }
                line.push(b'\n');
                if let Some(f) = files.get_mut(&path)
                    && f.write_all(&line).is_err()
                {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
            Ok(Message::Stop) | Err(RecvTimeoutError::Disconnected) => break,
            Err(RecvTimeoutError::Timeout) => {}
        }
        if last_flush.elapsed() >= Duration::from_millis(500) {
            for f in files.values_mut() {
                let _ = f.flush();
            }
            last_flush = Instant::now();
        }
    }
    // What arrived before the stop is still in the channel.
    while let Ok(Message::Sample(key, payload)) = rx.try_recv() {
        if let Some((path, mut line)) = route(dir, &keys, &key, &payload, &mut seen)
            && let Some(f) = files.get_mut(&path)
        {
            line.push(b'\n');
            let _ = f.write_all(&line);
        }
    }
    for f in files.values_mut() {
        let _ = f.flush();
    }
}

/// Which transitions the recordings under `dir` already hold (a restarted orchestrator's
/// recorder must not write them again when they are resent or filled in).
fn transitions_on_disk(dir: &Path) -> protocol::SeqTracker {
    #[derive(serde::Deserialize)]
    struct Id {
        station: String,
        session: String,
        seq: u64,
    }
    let mut seen = protocol::SeqTracker::default();
    let Ok(entries) = std::fs::read_dir(dir.join("sessions")) else { return seen };
    for entry in entries.flatten() {
        let (ids, _) = read_lines::<Id>(&entry.path().join("transition.jsonl"));
        for id in ids {
            seen.accept(&id.station, &id.session, id.seq);
        }
    }
    seen
}

/// Cuts every `.jsonl` under `dir` back to its last complete line.
fn repair_torn_lines(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            repair_torn_lines(&path);
        } else if path.extension().is_some_and(|e| e == "jsonl")
            && let Ok(bytes) = std::fs::read(&path)
            && !bytes.is_empty()
            && bytes.last() != Some(&b'\n')
        {
            let keep = bytes.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1);
            if let Ok(f) = std::fs::OpenOptions::new().write(true).open(&path) {
                let _ = f.set_len(keep as u64);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_go_to_their_session_and_hostile_ids_nowhere() {
        let dir = Path::new("/rec");
        let body = br#"{"session":"s01-a1","seq":3}"#;
        let keys = StudyKeys::new("x").expect("keys");
        let seen = &mut protocol::SeqTracker::default();
        let key = "blendlab/x/station/st-a/transition";
        let (path, _) = route(dir, &keys, key, body, seen).expect("routed");
        assert_eq!(path, dir.join("sessions/s01-a1/transition.jsonl"));
        assert!(route(dir, &keys, key, body, seen).is_none(), "a resent transition is recorded once");
        assert!(route(dir, &keys, key, br#"{"session":"s01-a1","seq":4}"#, seen).is_some());
        assert!(route(dir, &keys, key, br#"{"session":"../../etc"}"#, seen).is_none());
        assert!(route(dir, &keys, key, b"not json", seen).is_none());
        assert!(route(dir, &keys, "blendlab/x/station/st-a", body, seen).is_none());
        assert!(route(dir, &keys, key, br#"{"session":"s01-a1"}"#, seen).is_none(), "a transition without a seq");
        assert!(route(dir, &keys, key, br#"{"session":"s01-a1","seq":5} trailing"#, seen).is_none());
    }

    #[test]
    fn a_message_is_recorded_as_published_on_one_line() {
        let dir = Path::new("/rec");
        let keys = StudyKeys::new("x").expect("keys");
        let seen = &mut protocol::SeqTracker::default();
        let key = "blendlab/x/station/st-a/decision";
        let compact = br#"{"seq":1,"session":"s01-a1","x":[1.5e-3,2]}"#;
        assert_eq!(route(dir, &keys, key, compact, seen).expect("routed").1, compact.to_vec());
        let pretty = b"{\n  \"session\": \"s01-a1\",\r\n  \"x\": [1, 2]\n}";
        let (_, line) = route(dir, &keys, key, pretty, seen).expect("routed");
        assert_eq!(line, br#"{"session":"s01-a1","x":[1,2]}"#.to_vec());
    }

    /// A restarted recorder knows what the directory holds: a transition heard before the kill
    /// and filled in again after it is on one line, the one the kill cost is added.
    #[test]
    fn a_fill_in_after_a_restart_records_only_what_is_missing() {
        let dir = tempfile::tempdir().expect("dir");
        let file = dir.path().join("sessions/s01-a1/transition.jsonl");
        std::fs::create_dir_all(file.parent().expect("parent")).expect("mkdir");
        let line = |seq: u64| format!(r#"{{"station":"st-a","session":"s01-a1","seq":{seq}}}"#);
        std::fs::write(&file, format!("{}\n{}\n", line(0), line(1))).expect("write");
        let (tx, rx) = sync_channel(16);
        let writer = {
            let dir = dir.path().to_path_buf();
            std::thread::spawn(move || write_loop(&dir, "x", &rx, &AtomicU64::new(0)))
        };
        let key = "blendlab/x/station/st-a/transition";
        for seq in [1, 2, 2] {
            tx.send(Message::Sample(key.into(), line(seq).into_bytes())).expect("send");
        }
        let (ack, written) = sync_channel(1);
        tx.send(Message::Flush(ack)).expect("flush");
        written.recv_timeout(Duration::from_secs(10)).expect("written");
        assert_eq!(std::fs::read_to_string(&file).expect("read"), format!("{}\n{}\n{}\n", line(0), line(1), line(2)));
        tx.send(Message::Stop).expect("stop");
        writer.join().expect("writer");
    }

    #[test]
    fn a_torn_last_line_is_cut_off() {
        let dir = tempfile::tempdir().expect("dir");
        let path = dir.path().join("a.jsonl");
        std::fs::write(&path, "{\"a\":1}\n{\"a\":").expect("write");
        repair_torn_lines(dir.path());
        let (rows, bad) = read_lines::<serde_json::Value>(&path);
        assert_eq!((rows.len(), bad), (1, 0));
    }
}
