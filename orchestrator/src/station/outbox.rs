//! The station's outbox: every transition it publishes, held until the learner acknowledges
//! it and kept on disk (one JSON Lines file per session) so that neither a learner's crash, a
//! partition nor the station's own crash loses one. A restarted station on the same directory
//! picks up what its predecessor still held and sends it again; the learner drops what it
//! already has (exactly once by (station, session, seq)).
//!
//! Durability is group-committed behind the put: a transition is published, its record written
//! to the session's file at once (from then on a crash of the station's process keeps it: the
//! kernel has it), and the file fsynced on the resender's next tick (within 50 ms). Writing and
//! fsyncing ahead of the put, as this outbox first did, bought nothing: until the flush is done
//! a machine crash loses the transition either way (ahead, it was never sent; behind, it was
//! sent and the learner most likely has it), and once it is done it is safe either way. What it
//! cost was the flush on every transition's path and on its station's thread: with 64 stations
//! on one disk, ingest p99 38 ms with it, 22 to 35 ms with this group commit, 12 to 21 ms with
//! no fsync at all. Acknowledgements are applied
//! on the resender's thread too, never on Zenoh's delivery thread, which must not wait for a
//! disk.
//!
//! Resends back off: a transition unacknowledged `resend_after` after publication is sent
//! again, then after twice that, four times, ... up to `resend_max_interval`. A sign that the
//! path is open again (an acknowledgement arrives, or the learner's liveliness token appears:
//! a learner restarted or a partition healed) makes everything that is backing off due at
//! once, so recovery does not wait for the longest interval.
//!
//! File format (`<dir>/<session>.jsonl`, one record per line):
//! `{"held":{"seq":N,"key":"...","subject":"...","payload":"<the envelope's JSON>"}}` when a
//! transition is published, `{"acked":N}` when everything through `N` is acknowledged. A file
//! whose transitions are all acknowledged is deleted. A torn last line (a kill mid-write) is
//! cut off when the directory is opened again; any other unreadable line is an error naming
//! the file and line, never skipped.

use blendlab_core::wire::keyspace::Stream;
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use zenoh::Wait as _;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use blendlab_core::wire::protocol::{self, StudyKeys, valid_id};

#[derive(Debug, thiserror::Error)]
pub enum OutboxError {
    #[error("outbox {path}: {message}")]
    Disk { path: String, message: String },
    #[error("outbox {path}:{line}: {message}; move the file aside to start without it")]
    Corrupt { path: String, line: usize, message: String },
    #[error("outbox {path} is in use by another station process")]
    Locked { path: String },
    #[error(
        "outbox full: {held} transitions ({bytes} bytes) unacknowledged, the bound is {max_entries} transitions \
         or {max_bytes} bytes: the learner has been unreachable too long to hold more"
    )]
    Full { held: usize, bytes: u64, max_entries: usize, max_bytes: u64 },
    #[error("outbox: {0}")]
    Zenoh(String),
    #[error("outbox: `{0}` is not a valid session id for a file name")]
    BadSession(String),
}

/// How an outbox holds and resends. `dir: None` keeps it in memory only (in-process studies,
/// where the station and the learner share the process's fate).
#[derive(Debug, Clone)]
pub struct OutboxSettings {
    pub dir: Option<PathBuf>,
    pub resend_after: Duration,
    pub resend_max_interval: Duration,
    pub max_entries: usize,
    pub max_bytes: u64,
}

/// A whole paper session is 360 transitions of about 1.5 kB; this is days of a learner away.
pub const MAX_ENTRIES: usize = 100_000;
pub const MAX_BYTES: u64 = 512 * 1024 * 1024;

impl OutboxSettings {
    pub fn new(dir: Option<PathBuf>, resend_after_s: f64, resend_max_interval_s: f64) -> Self {
        Self {
            dir,
            resend_after: Duration::from_secs_f64(resend_after_s),
            resend_max_interval: Duration::from_secs_f64(resend_max_interval_s.max(resend_after_s)),
            max_entries: MAX_ENTRIES,
            max_bytes: MAX_BYTES,
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
enum Record {
    Held { seq: u64, key: String, subject: String, payload: String },
    Acked(u64),
}

#[derive(Debug)]
struct Entry {
    key: String,
    subject: String,
    payload: Vec<u8>,
    due: Instant,
    resends: u32,
}

#[derive(Debug, Default)]
struct Queue {
    held: BTreeMap<u64, Entry>,
    file: Option<File>,
    /// Lines in the file, to know when rewriting it pays.
    lines: usize,
    resent: u64,
    /// Held by a previous process on this directory.
    recovered: bool,
}

#[derive(Debug, Default)]
struct Inner {
    queues: BTreeMap<String, Queue>,
    last_ack: Option<Instant>,
    /// When the learner's liveliness token went away (none: present, or never seen).
    learner_gone_at: Option<Instant>,
    bytes: u64,
    entries: usize,
    resent: u64,
}

/// What a restarted station found in its outbox directory.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Recovered {
    pub session: String,
    pub transitions: u64,
    /// Torn last lines cut off.
    pub torn_lines: u64,
}

/// What a `forget` removed from the outbox.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Forgotten {
    pub transitions: u64,
    pub files: u64,
}

struct Shared {
    inner: Mutex<Inner>,
    settings: OutboxSettings,
    stop: AtomicBool,
    /// Files written since their last fsync, flushed on the resender's next tick (with their
    /// directory where the file is new to this process: its entry must reach the disk too).
    unflushed: Mutex<Vec<Written>>,
}

/// A session file written since its last fsync.
#[derive(Debug)]
struct Written {
    path: PathBuf,
    file: File,
    opened_now: bool,
}

/// One station's outbox (one station id; a worker keeps one across its sessions).
pub struct Outbox {
    shared: Arc<Shared>,
    station: String,
    recovered: Vec<Recovered>,
    resender: Option<std::thread::JoinHandle<()>>,
    _lock: Option<File>,
    _ack_subscriber: zenoh::pubsub::Subscriber<()>,
    _learner_watch: zenoh::pubsub::Subscriber<()>,
}

impl std::fmt::Debug for Outbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outbox").field("station", &self.station).field("dir", &self.shared.settings.dir).finish()
    }
}

fn disk(path: &Path, e: impl std::fmt::Display) -> OutboxError {
    OutboxError::Disk { path: path.display().to_string(), message: e.to_string() }
}

impl Outbox {
    /// Opens the outbox of `station` (recovering what a previous process left in `dir`),
    /// listens for the learner's acknowledgements and starts resending.
    pub fn open(
        session: &zenoh::Session,
        keys: &StudyKeys,
        station: &str,
        settings: OutboxSettings,
    ) -> Result<Self, OutboxError> {
        let mut inner = Inner::default();
        let mut recovered = Vec::new();
        let lock = match &settings.dir {
            Some(dir) => {
                std::fs::create_dir_all(dir).map_err(|e| disk(dir, e))?;
                let lock_path = dir.join("outbox.lock");
                let lock = OpenOptions::new()
                    .create(true)
                    .truncate(false)
                    .write(true)
                    .open(&lock_path)
                    .map_err(|e| disk(&lock_path, e))?;
                if lock.try_lock().is_err() {
                    return Err(OutboxError::Locked { path: dir.display().to_string() });
                }
                recovered = recover(dir, &mut inner)?;
                Some(lock)
            }
            None => None,
        };
        let shared = Arc::new(Shared {
            inner: Mutex::new(inner),
            settings,
            stop: AtomicBool::new(false),
            unflushed: Mutex::new(Vec::new()),
        });
        let ack_key = keys.ack(station).map_err(|e| OutboxError::Zenoh(e.to_string()))?;
        // Acknowledgements are applied on the resender's thread, never on Zenoh's delivery
        // thread: applying one writes (or rewrites and fsyncs) the session's file, and Zenoh's
        // delivery of every other sample of the session would wait for that disk.
        let (acks, acks_in) = std::sync::mpsc::channel::<(String, u64)>();
        let ack_subscriber = {
            let study = keys.study().to_string();
            session
                .declare_subscriber(&ack_key)
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes();
                    if bytes.len() > protocol::limits::ACK {
                        return;
                    }
                    if let Ok(ack) = serde_json::from_slice::<protocol::AckBody>(&bytes)
                        && ack.study == study
                    {
                        let _ = acks.send((ack.session, ack.acked_through));
                    }
                })
                .wait()
                .map_err(|e| OutboxError::Zenoh(format!("subscribing to {ack_key}: {e}")))?
        };
        let learner_key = keys.all_learners_alive();
        let learner_watch = {
            let shared = shared.clone();
            session
                .liveliness()
                .declare_subscriber(&learner_key)
                // With the tokens already there: zenoh 1.10 sends a client the undeclaration of a
                // token whose declaration it never sent it, and the client logs `ERROR Unknown
                // token id=0` (at every study's end, when the learner's token goes).
                .history(true)
                .callback(move |sample| match sample.kind() {
                    SampleKind::Put => shared.learner_back(),
                    SampleKind::Delete => shared.learner_gone(),
                })
                .wait()
                .map_err(|e| OutboxError::Zenoh(format!("watching {learner_key}: {e}")))?
        };
        let resender = {
            let (shared, session) = (shared.clone(), session.clone());
            std::thread::Builder::new()
                .name(format!("outbox-{station}"))
                .spawn(move || shared.resend_loop(&session, &acks_in))
                .map_err(|e| OutboxError::Zenoh(format!("starting the resender: {e}")))?
        };
        Ok(Self {
            shared,
            station: station.into(),
            recovered,
            resender: Some(resender),
            _lock: lock,
            _ack_subscriber: ack_subscriber,
            _learner_watch: learner_watch,
        })
    }

    pub fn station(&self) -> &str {
        &self.station
    }

    /// Sessions a previous process left unacknowledged here; being resent.
    pub fn recovered(&self) -> &[Recovered] {
        &self.recovered
    }

    /// Holds the transition, publishes it, then writes its record to the session's file (with
    /// a directory; fsynced on the resender's next tick).
    pub fn send(
        &self,
        session: &zenoh::Session,
        session_id: &str,
        subject: &str,
        seq: u64,
        key: &str,
        payload: Vec<u8>,
    ) -> Result<(), OutboxError> {
        let line = self.shared.hold(session_id, subject, seq, key, &payload)?;
        let put = session
            .put(key, payload)
            .congestion_control(CongestionControl::Block)
            .priority(crate::net::priority(Stream::Transition))
            .wait()
            .map_err(|e| OutboxError::Zenoh(format!("put on {key}: {e}")));
        if let Some(line) = line {
            self.shared.persist(session_id, seq, &line)?;
        }
        put
    }

    pub fn unacknowledged(&self, session_id: &str) -> u64 {
        self.shared.with(|i| i.queues.get(session_id).map_or(0, |q| q.held.len() as u64))
    }

    pub fn resent(&self, session_id: &str) -> u64 {
        self.shared.with(|i| i.queues.get(session_id).map_or(0, |q| q.resent))
    }

    /// Waits up to `timeout` for `session_id`'s transitions to be acknowledged; returns how
    /// many are not.
    pub fn settle(&self, session_id: &str, timeout: Duration) -> u64 {
        let deadline = Instant::now() + timeout;
        loop {
            let left = self.unacknowledged(session_id);
            if left == 0 || Instant::now() >= deadline {
                return left;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Drops every held transition of `subject` and the files left without any (`study forget`).
    pub fn forget_subject(&self, subject: &str) -> Result<Forgotten, OutboxError> {
        self.shared.forget_subject(subject)
    }
}

impl Drop for Outbox {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(handle) = self.resender.take() {
            let _ = handle.join();
        }
    }
}

impl Shared {
    fn with<T>(&self, f: impl FnOnce(&mut Inner) -> T) -> T {
        let mut inner = self.inner.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        f(&mut inner)
    }

    fn file_of(&self, session_id: &str) -> Option<PathBuf> {
        self.settings.dir.as_ref().map(|d| d.join(format!("{session_id}.jsonl")))
    }

    /// Holds the transition in memory and returns its file record's line (with a directory),
    /// for `persist` to write once it is sent.
    fn hold(
        &self,
        session_id: &str,
        subject: &str,
        seq: u64,
        key: &str,
        payload: &[u8],
    ) -> Result<Option<Vec<u8>>, OutboxError> {
        if !valid_id(session_id) {
            return Err(OutboxError::BadSession(session_id.into()));
        }
        let line = match self.file_of(session_id) {
            Some(path) => {
                let text = std::str::from_utf8(payload).map_err(|e| disk(&path, format!("payload not UTF-8: {e}")))?;
                let record = Record::Held { seq, key: key.into(), subject: subject.into(), payload: text.to_string() };
                Some(record_line(&record, &path)?)
            }
            None => None,
        };
        let s = &self.settings;
        self.with(|inner| {
            let bytes = payload.len() as u64;
            if inner.entries + 1 > s.max_entries || inner.bytes + bytes > s.max_bytes {
                return Err(OutboxError::Full {
                    held: inner.entries,
                    bytes: inner.bytes,
                    max_entries: s.max_entries,
                    max_bytes: s.max_bytes,
                });
            }
            let queue = inner.queues.entry(session_id.into()).or_default();
            let entry = Entry {
                key: key.into(),
                subject: subject.into(),
                payload: payload.to_vec(),
                due: Instant::now() + s.resend_after,
                resends: 0,
            };
            match queue.held.insert(seq, entry) {
                None => inner.entries += 1,
                Some(replaced) => inner.bytes -= replaced.payload.len() as u64,
            }
            inner.bytes += bytes;
            Ok(line)
        })
    }

    /// Appends a sent transition's record `line` to the session's file, for the resender to
    /// fsync, unless an acknowledgement has already released the transition. The write happens
    /// outside the lock, which `settle` and the resender take.
    fn persist(&self, session_id: &str, seq: u64, line: &[u8]) -> Result<(), OutboxError> {
        let Some(path) = self.file_of(session_id) else { return Ok(()) };
        let file = self.with(|inner| -> Result<Option<(File, bool)>, OutboxError> {
            let Some(queue) = inner.queues.get_mut(session_id).filter(|q| q.held.contains_key(&seq)) else {
                return Ok(None);
            };
            let opened_now = queue.file.is_none();
            let file = open_for_append(queue, &path)?.try_clone().map_err(|e| disk(&path, e))?;
            queue.lines += 1;
            Ok(Some((file, opened_now)))
        })?;
        match file {
            // One write on an append-only descriptor: it cannot interleave with an
            // acknowledgement's line.
            Some((mut file, opened_now)) => {
                file.write_all(line).map_err(|e| disk(&path, e))?;
                let written = Written { path, file, opened_now };
                self.unflushed.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(written);
                Ok(())
            }
            None => Ok(()),
        }
    }

    fn acknowledge(&self, session_id: &str, through: u64) {
        let path = self.file_of(session_id);
        self.with(|inner| {
            let Some(queue) = inner.queues.get_mut(session_id) else { return };
            let kept = queue.held.split_off(&(through.saturating_add(1)));
            let gone = std::mem::replace(&mut queue.held, kept);
            let freed: u64 = gone.values().map(|e| e.payload.len() as u64).sum();
            let any_gone = !gone.is_empty();
            let empty = queue.held.is_empty();
            if any_gone && let Some(path) = &path {
                let result = if empty {
                    queue.file = None;
                    queue.lines = 0;
                    remove_if_there(path)
                } else if queue.lines > 4 * queue.held.len() + 1000 {
                    rewrite(queue, path)
                } else {
                    // Not fsynced: a lost acknowledgement only makes a repeat the learner drops.
                    append(queue, path, &Record::Acked(through))
                };
                if let Err(e) = result {
                    tracing::warn!("{e}");
                }
            }
            if empty && queue.recovered {
                inner.queues.remove(session_id);
            }
            inner.entries -= gone.len();
            inner.bytes -= freed;
            // The first acknowledgement after a silence means the path to the learner works
            // again: what was backing off need not wait. (Not every one: a burst of them would
            // resend everything once per acknowledgement.)
            let now = Instant::now();
            let after_silence = inner.last_ack.is_none_or(|t| now.duration_since(t) >= self.settings.resend_after);
            inner.last_ack = Some(now);
            if any_gone && after_silence {
                for entry in inner.queues.values_mut().flat_map(|q| q.held.values_mut()) {
                    if entry.resends > 0 {
                        entry.due = now;
                        entry.resends = 0;
                    }
                }
            }
        });
    }

    /// The learner's token appeared (a restart, a healed partition): everything goes now.
    fn learner_back(&self) {
        let now = Instant::now();
        self.with(|inner| {
            inner.learner_gone_at = None;
            for entry in inner.queues.values_mut().flat_map(|q| q.held.values_mut()) {
                entry.due = entry.due.min(now);
                entry.resends = 0;
            }
        });
    }

    fn learner_gone(&self) {
        self.with(|inner| inner.learner_gone_at = Some(Instant::now()));
    }

    /// Marks what is due as sent now, with its next interval doubled, and returns it. While
    /// the learner's token is gone nothing is sent (it would go nowhere), but not for longer
    /// than `resend_max_interval`: liveliness is a hint, acknowledgements are the truth.
    fn take_due(&self) -> Vec<(String, Vec<u8>)> {
        let now = Instant::now();
        let s = &self.settings;
        self.with(|inner| {
            if inner.learner_gone_at.is_some_and(|t| now.duration_since(t) < s.resend_max_interval) {
                return Vec::new();
            }
            let mut due = Vec::new();
            for queue in inner.queues.values_mut() {
                for entry in queue.held.values_mut().filter(|e| e.due <= now) {
                    entry.resends = entry.resends.saturating_add(1);
                    entry.due = now + backoff(s, entry.resends);
                    queue.resent += 1;
                    due.push((entry.key.clone(), entry.payload.clone()));
                }
            }
            inner.resent += due.len() as u64;
            due
        })
    }

    /// fsyncs every file written since the last call: the group commit of what was sent.
    fn flush_written(&self) -> usize {
        let written = std::mem::take(&mut *self.unflushed.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
        for w in &written {
            if let Err(e) = w.file.sync_data() {
                tracing::warn!("{}", disk(&w.path, e));
            }
        }
        if written.iter().any(|w| w.opened_now)
            && let Some(dir) = &self.settings.dir
            && let Err(e) = sync_dir(dir)
        {
            tracing::warn!("{}", disk(dir, e));
        }
        written.len()
    }

    /// Applies acknowledgements as they come and resends what is due, until the outbox closes.
    fn resend_loop(&self, session: &zenoh::Session, acks: &std::sync::mpsc::Receiver<(String, u64)>) {
        const TICK: Duration = Duration::from_millis(50);
        let mut next_resend = Instant::now();
        while !self.stop.load(Ordering::Relaxed) {
            match acks.recv_timeout(next_resend.saturating_duration_since(Instant::now()).min(TICK)) {
                Ok((session_id, through)) => {
                    self.acknowledge(&session_id, through);
                    for (session_id, through) in acks.try_iter() {
                        self.acknowledge(&session_id, through);
                    }
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => std::thread::sleep(TICK),
            }
            if Instant::now() < next_resend {
                continue;
            }
            next_resend = Instant::now() + TICK;
            self.flush_written();
            for (key, payload) in self.take_due() {
                if let Err(e) = session
                    .put(&key, payload)
                    .congestion_control(CongestionControl::Block)
                    .priority(crate::net::priority(Stream::Transition))
                    .wait()
                {
                    tracing::warn!("outbox: resending on {key}: {e}");
                }
            }
        }
    }

    fn forget_subject(&self, subject: &str) -> Result<Forgotten, OutboxError> {
        let dir = self.settings.dir.clone();
        self.with(|inner| {
            let mut out = Forgotten::default();
            let sessions: Vec<String> = inner.queues.keys().cloned().collect();
            for session_id in sessions {
                let Some(queue) = inner.queues.get_mut(&session_id) else { continue };
                let before = queue.held.len();
                let mut freed = 0;
                queue.held.retain(|_, e| {
                    let keep = e.subject != subject;
                    if !keep {
                        freed += e.payload.len() as u64;
                    }
                    keep
                });
                let removed = before - queue.held.len();
                if removed == 0 {
                    continue;
                }
                out.transitions += removed as u64;
                inner.entries -= removed;
                inner.bytes -= freed;
                if let Some(dir) = &dir {
                    let path = dir.join(format!("{session_id}.jsonl"));
                    if queue.held.is_empty() {
                        queue.file = None;
                        queue.lines = 0;
                        remove_if_there(&path)?;
                        out.files += 1;
                    } else {
                        rewrite(queue, &path)?;
                    }
                }
                if queue.held.is_empty() {
                    inner.queues.remove(&session_id);
                }
            }
            Ok(out)
        })
    }
}

/// How long after its `resends`-th resend a transition is sent again.
fn backoff(settings: &OutboxSettings, resends: u32) -> Duration {
    let factor = 2u32.saturating_pow(resends.min(20));
    settings.resend_after.saturating_mul(factor).min(settings.resend_max_interval)
}

fn remove_if_there(path: &Path) -> Result<(), OutboxError> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(disk(path, e)),
        _ => Ok(()),
    }
}

/// A record as its file line.
fn record_line(record: &Record, path: &Path) -> Result<Vec<u8>, OutboxError> {
    let mut line = serde_json::to_vec(record).map_err(|e| disk(path, e))?;
    line.push(b'\n');
    Ok(line)
}

/// The queue's file, opened for appending where it is not open yet.
fn open_for_append<'q>(queue: &'q mut Queue, path: &Path) -> Result<&'q mut File, OutboxError> {
    if queue.file.is_none() {
        queue.file = Some(OpenOptions::new().create(true).append(true).open(path).map_err(|e| disk(path, e))?);
    }
    queue.file.as_mut().ok_or_else(|| disk(path, "not open"))
}

/// Appends `record` to the queue's file; not fsynced.
fn append(queue: &mut Queue, path: &Path, record: &Record) -> Result<(), OutboxError> {
    let line = record_line(record, path)?;
    open_for_append(queue, path)?.write_all(&line).map_err(|e| disk(path, e))?;
    queue.lines += 1;
    Ok(())
}

/// Replaces the file by one holding only what is still held (tmp, fsync, rename).
fn rewrite(queue: &mut Queue, path: &Path) -> Result<(), OutboxError> {
    let tmp = path.with_extension("jsonl.tmp");
    {
        let mut file = File::create(&tmp).map_err(|e| disk(&tmp, e))?;
        for (seq, e) in &queue.held {
            let payload = String::from_utf8_lossy(&e.payload).into_owned();
            let record = Record::Held { seq: *seq, key: e.key.clone(), subject: e.subject.clone(), payload };
            let mut line = serde_json::to_vec(&record).map_err(|e| disk(&tmp, e))?;
            line.push(b'\n');
            file.write_all(&line).map_err(|e| disk(&tmp, e))?;
        }
        file.sync_all().map_err(|e| disk(&tmp, e))?;
    }
    queue.file = None;
    std::fs::rename(&tmp, path).map_err(|e| disk(path, e))?;
    queue.lines = queue.held.len();
    if let Some(dir) = path.parent() {
        sync_dir(dir).map_err(|e| disk(dir, e))?;
    }
    Ok(())
}

/// fsyncs a directory, so that files created or renamed in it survive a machine crash.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

/// What an outbox directory holds, read as a restarted station reads it (torn last lines cut
/// off, emptied files removed), without taking it over.
pub fn read_dir(dir: &Path) -> Result<Vec<Recovered>, OutboxError> {
    recover(dir, &mut Inner::default())
}

/// Reads every session file of `dir` into `inner`, cutting torn last lines; due at once.
fn recover(dir: &Path, inner: &mut Inner) -> Result<Vec<Recovered>, OutboxError> {
    let mut found = Vec::new();
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| disk(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
        .collect();
    names.sort();
    for path in names {
        let Some(session_id) = path.file_stem().and_then(|s| s.to_str()).map(str::to_string) else { continue };
        if !valid_id(&session_id) {
            continue;
        }
        let text = std::fs::read(&path).map_err(|e| disk(&path, e))?;
        let mut queue = Queue { recovered: true, ..Queue::default() };
        let (mut good_len, mut torn) = (0usize, 0u64);
        let mut lines = text.split_inclusive(|b| *b == b'\n').enumerate().peekable();
        while let Some((i, raw)) = lines.next() {
            let last = lines.peek().is_none();
            let complete = raw.ends_with(b"\n");
            let parsed = serde_json::from_slice::<Record>(raw.strip_suffix(b"\n").unwrap_or(raw));
            // Only the last line can lack its newline: a kill mid-write tore it, and it is cut off.
            let record = match parsed {
                Ok(record) if complete => record,
                Err(e) if !last => {
                    return Err(OutboxError::Corrupt {
                        path: path.display().to_string(),
                        line: i + 1,
                        message: e.to_string(),
                    });
                }
                _ => {
                    torn += 1;
                    continue;
                }
            };
            good_len += raw.len();
            queue.lines += 1;
            match record {
                Record::Held { seq, key, subject, payload } => {
                    let entry = Entry { key, subject, payload: payload.into_bytes(), due: Instant::now(), resends: 0 };
                    queue.held.insert(seq, entry);
                }
                Record::Acked(through) => {
                    queue.held = queue.held.split_off(&(through.saturating_add(1)));
                }
            }
        }
        if torn > 0 {
            let file = OpenOptions::new().write(true).open(&path).map_err(|e| disk(&path, e))?;
            file.set_len(good_len as u64).map_err(|e| disk(&path, e))?;
            file.sync_all().map_err(|e| disk(&path, e))?;
        }
        if queue.held.is_empty() {
            std::fs::remove_file(&path).map_err(|e| disk(&path, e))?;
            continue;
        }
        found.push(Recovered { session: session_id.clone(), transitions: queue.held.len() as u64, torn_lines: torn });
        inner.entries += queue.held.len();
        inner.bytes += queue.held.values().map(|e| e.payload.len() as u64).sum::<u64>();
        inner.queues.insert(session_id, queue);
    }
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(dir: Option<&Path>) -> OutboxSettings {
        OutboxSettings { dir: dir.map(Path::to_path_buf), ..OutboxSettings::new(None, 0.05, 0.4) }
    }

    fn shared(dir: Option<&Path>) -> Shared {
        let mut inner = Inner::default();
        if let Some(d) = dir {
            std::fs::create_dir_all(d).expect("dir");
            recover(d, &mut inner).expect("recover");
        }
        Shared {
            inner: Mutex::new(inner),
            settings: settings(dir),
            stop: AtomicBool::new(false),
            unflushed: Mutex::new(Vec::new()),
        }
    }

    /// What `Outbox::send` does around its put: holds the transition and writes its record.
    fn sent(
        outbox: &Shared,
        session: &str,
        subject: &str,
        seq: u64,
        key: &str,
        payload: &[u8],
    ) -> Result<(), OutboxError> {
        if let Some(line) = outbox.hold(session, subject, seq, key, payload)? {
            outbox.persist(session, seq, &line)?;
        }
        Ok(())
    }

    fn payload(seq: u64) -> Vec<u8> {
        format!("{{\"seq\":{seq},\"body\":\"line\\nbreak\"}}").into_bytes()
    }

    #[test]
    fn what_is_unacknowledged_survives_the_process_and_what_is_acknowledged_does_not() {
        let dir = tempfile::tempdir().expect("dir");
        let outbox = shared(Some(dir.path()));
        for seq in 0..5 {
            sent(&outbox, "s01-a1", "s01", seq, "k/transition", &payload(seq)).expect("hold");
        }
        sent(&outbox, "s02-a1", "s02", 0, "k/transition", &payload(0)).expect("hold");
        outbox.acknowledge("s01-a1", 1);
        outbox.acknowledge("s02-a1", 0);
        assert!(!dir.path().join("s02-a1.jsonl").exists(), "a fully acknowledged session leaves no file");
        drop(outbox);
        let mut inner = Inner::default();
        let found = recover(dir.path(), &mut inner).expect("recover");
        assert_eq!(found, vec![Recovered { session: "s01-a1".into(), transitions: 3, torn_lines: 0 }]);
        let queue = &inner.queues["s01-a1"];
        assert_eq!(queue.held.keys().copied().collect::<Vec<_>>(), vec![2, 3, 4]);
        assert_eq!(queue.held[&3].payload, payload(3), "payloads come back byte for byte");
        assert_eq!((inner.entries, inner.bytes), (3, (2..5).map(|s| payload(s).len() as u64).sum()));
    }

    #[test]
    fn a_sent_record_waits_for_the_next_flush_and_an_acknowledged_one_is_not_written() {
        let dir = tempfile::tempdir().expect("dir");
        let outbox = shared(Some(dir.path()));
        sent(&outbox, "s01-a1", "s01", 0, "k", &payload(0)).expect("sent");
        let path = dir.path().join("s01-a1.jsonl");
        assert_eq!(std::fs::read_to_string(&path).expect("file").lines().count(), 1, "written at once");
        assert_eq!(outbox.flush_written(), 1);
        assert_eq!(outbox.flush_written(), 0, "flushed once");
        // Acknowledged between the put and the write: nothing to keep.
        let line = outbox.hold("s01-a1", "s01", 1, "k", &payload(1)).expect("hold").expect("a line");
        outbox.acknowledge("s01-a1", 1);
        outbox.persist("s01-a1", 1, &line).expect("persist");
        assert!(!path.exists(), "a session with nothing held leaves no file");
        assert_eq!(outbox.flush_written(), 0);
    }

    #[test]
    fn a_torn_last_line_is_cut_off_and_a_corrupt_one_before_it_is_an_error() {
        let dir = tempfile::tempdir().expect("dir");
        let outbox = shared(Some(dir.path()));
        for seq in 0..3 {
            sent(&outbox, "s01-a1", "s01", seq, "k", &payload(seq)).expect("hold");
        }
        drop(outbox);
        let path = dir.path().join("s01-a1.jsonl");
        let whole = std::fs::read(&path).expect("read");
        std::fs::write(&path, [&whole[..], b"{\"held\":{\"seq\":3,\"ke"].concat()).expect("tear");
        let mut inner = Inner::default();
        let found = recover(dir.path(), &mut inner).expect("a torn line is expected after a kill");
        assert_eq!(found[0].transitions, 3);
        assert_eq!(found[0].torn_lines, 1);
        assert_eq!(std::fs::read(&path).expect("read"), whole, "cut back to the last whole line");

        let mut lines: Vec<&[u8]> = whole.split_inclusive(|b| *b == b'\n').collect();
        lines[1] = b"not json\n";
        std::fs::write(&path, lines.concat()).expect("corrupt");
        let err = recover(dir.path(), &mut Inner::default()).expect_err("corrupt middle line");
        assert!(matches!(&err, OutboxError::Corrupt { line: 2, .. }), "{err}");
        assert!(err.to_string().contains("s01-a1.jsonl:2"), "{err}");
    }

    #[test]
    fn the_outbox_is_bounded_and_says_so() {
        let outbox = shared(None);
        let bounded = Shared { settings: OutboxSettings { max_entries: 3, ..settings(None) }, ..outbox };
        for seq in 0..3 {
            sent(&bounded, "a", "s", seq, "k", &payload(seq)).expect("hold");
        }
        let err = sent(&bounded, "a", "s", 3, "k", &payload(3)).expect_err("full");
        assert!(err.to_string().contains("3 transitions"), "{err}");
        bounded.acknowledge("a", 0);
        sent(&bounded, "a", "s", 3, "k", &payload(3)).expect("room again after an acknowledgement");
    }

    #[test]
    fn resends_back_off_pause_while_the_learner_is_gone_and_go_at_once_when_the_path_opens() {
        let s = settings(None);
        let waits: Vec<u128> = (1..6).map(|n| backoff(&s, n).as_millis()).collect();
        assert_eq!(waits, vec![100, 200, 400, 400, 400]);
        let outbox = shared(None);
        sent(&outbox, "a", "s", 0, "k", &payload(0)).expect("hold");
        sent(&outbox, "a", "s", 1, "k", &payload(1)).expect("hold");
        assert!(outbox.take_due().is_empty(), "not before resend_after");
        outbox.learner_gone();
        outbox.with(|i| i.queues.values_mut().for_each(|q| q.held.values_mut().for_each(|e| e.due = Instant::now())));
        assert!(outbox.take_due().is_empty(), "nothing is sent while the learner is gone");
        outbox.learner_back();
        assert_eq!(outbox.take_due().len(), 2);
        assert!(outbox.take_due().is_empty(), "backing off");
        outbox.acknowledge("a", 0);
        assert_eq!(outbox.take_due().len(), 1, "the path is open: the other one goes at once");
        sent(&outbox, "a", "s", 2, "k", &payload(2)).expect("hold");
        outbox.acknowledge("a", 2);
        assert!(outbox.take_due().is_empty(), "an acknowledgement right after another flushes nothing");
        assert_eq!(outbox.with(|i| i.resent), 3);
    }

    #[test]
    fn forgetting_a_subject_drops_its_transitions_and_their_files_only() {
        let dir = tempfile::tempdir().expect("dir");
        let outbox = shared(Some(dir.path()));
        sent(&outbox, "s01-a1", "s01", 0, "k", &payload(0)).expect("hold");
        sent(&outbox, "s02-a1", "s02", 0, "k", &payload(0)).expect("hold");
        sent(&outbox, "s02-a1", "s02", 1, "k", &payload(1)).expect("hold");
        let gone = outbox.forget_subject("s02").expect("forget");
        assert_eq!(gone, Forgotten { transitions: 2, files: 1 });
        assert!(!dir.path().join("s02-a1.jsonl").exists());
        assert!(dir.path().join("s01-a1.jsonl").exists());
        assert_eq!(outbox.with(|i| i.entries), 1);
    }

    #[test]
    fn a_second_process_cannot_share_an_outbox_and_a_restarted_one_resends() {
        let dir = tempfile::tempdir().expect("dir");
        let session = zenoh::open(crate::net::local_config().expect("config")).wait().expect("session");
        let keys = StudyKeys::new("ob").expect("keys");
        let key = keys.transition("st").expect("key");
        let heard: Arc<Mutex<Vec<Vec<u8>>>> = Arc::default();
        let _sub = {
            let heard = heard.clone();
            session
                .declare_subscriber(&key)
                .callback(move |s| heard.lock().expect("heard").push(s.payload().to_bytes().into_owned()))
                .wait()
                .expect("subscribe")
        };
        let first = Outbox::open(&session, &keys, "st", settings(Some(dir.path()))).expect("open");
        let second = Outbox::open(&session, &keys, "st", settings(Some(dir.path())));
        assert!(matches!(second, Err(OutboxError::Locked { .. })), "{second:?}");
        for seq in 0..3 {
            first.send(&session, "p-a1", "p", seq, &key, payload(seq)).expect("send");
        }
        drop(first); // a crash, as far as the disk is concerned: nothing was acknowledged
        heard.lock().expect("heard").clear();
        let restarted = Outbox::open(&session, &keys, "st", settings(Some(dir.path()))).expect("reopen");
        assert_eq!(restarted.recovered()[0].transitions, 3);
        let deadline = Instant::now() + Duration::from_secs(10);
        while heard.lock().expect("heard").len() < 3 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut again = heard.lock().expect("heard").clone();
        again.sort();
        again.dedup();
        assert_eq!(again, (0..3).map(payload).collect::<Vec<_>>(), "sent again at once after the restart");
        let _ = session.close().wait();
    }
}
