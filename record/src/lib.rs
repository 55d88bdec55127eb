//! saferl-record: recording a run's key space to MCAP, reading it back, and replaying it.
//!
//! Layout of a recording:
//! - one channel per key expression, message encoding `saferl-bincode`, the
//!   raw envelope bytes as they crossed the wire; its schema is named after
//!   the message type (`saferl.TransitionBatch`, ...);
//! - episode summaries and metrics also on a mirror channel `<key>/json`
//!   (encoding `json`, schema encoding `jsonschema`) so that Foxglove plots
//!   them without plugins;
//! - a `saferl` metadata record with the run's name and config.
//!
//! Chunks are closed at least every `flush_every_s`, so a process that
//! crashes leaves a file that reads up to its last complete chunk.
//!
//! A resumed run writes its recording in further segments beside the first
//! (`recording-1.mcap`, ...); [`Recording::read_run`] reads them as one run
//! (see [`segments`]).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{anyhow, Context, Result};
use serde::Serialize;
use zenoh::{Session, Wait};

use saferl_bus::Rejects;
use saferl_core::config::{Compression, RecordConfig};
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{self as wire, AnyMessage, Control, Kind};

pub mod segments;
pub use segments::{
    first_segment, next_segment_path, resumed_segment, segment_paths, RunSegments, RECORDING_FILE,
    RESUMED_FROM, SEGMENT,
};

pub const BINARY_ENCODING: &str = "saferl-bincode";
pub const SCHEMA_ENCODING: &str = "saferl-serde";
pub const JSON_SUFFIX: &str = "/json";

pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Writes samples into one MCAP file.
pub struct McapRecorder {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    channels: HashMap<String, u16>,
    schemas: HashMap<Kind, u16>,
    json_schemas: HashMap<Kind, u16>,
    sequence: u32,
    flush_every: Duration,
    last_flush: Instant,
    counts: BTreeMap<String, u64>,
}

/// What a schema record says about the message layout (for humans and tools).
fn schema_text(kind: Kind) -> String {
    format!(
        "{}: serde struct encoded by bincode 2 (standard config, varint) after a header \
         (schema_version u16 = {}, kind u8 = {}); see saferl wire/src/lib.rs",
        kind.type_name(),
        wire::SCHEMA_VERSION,
        kind as u8
    )
}

fn json_schema(kind: Kind) -> serde_json::Value {
    let int = serde_json::json!({"type": "integer"});
    let num = serde_json::json!({"type": "number"});
    match kind {
        Kind::Episode => serde_json::json!({
            "title": "saferl.EpisodeSummary",
            "type": "object",
            "properties": {
                "actor": int, "episode": int, "env_index": int, "ret": num, "cost": num,
                "length": int, "env_steps": int, "policy_version": int,
                "terminated": {"type": "boolean"}
            }
        }),
        _ => serde_json::json!({
            "title": "saferl.Metrics",
            "type": "object",
            "properties": {
                "role": {"type": "string"}, "id": int, "env_steps": int, "updates": int,
                "wall_s": num,
                "values": {"type": "object", "additionalProperties": num}
            }
        }),
    }
}

/// The JSON mirror of a message, for the kinds that have one.
pub fn json_mirror(msg: &AnyMessage) -> Option<serde_json::Value> {
    match msg {
        AnyMessage::Episode(e) => serde_json::to_value(e).ok(),
        AnyMessage::Metrics(m) => {
            let values: serde_json::Map<String, serde_json::Value> = m
                .values
                .iter()
                .map(|(k, v)| (k.clone(), serde_json::json!(v)))
                .collect();
            Some(serde_json::json!({
                "role": m.role, "id": m.id, "env_steps": m.env_steps, "updates": m.updates,
                "wall_s": m.wall_s, "values": values
            }))
        }
        _ => None,
    }
}

impl McapRecorder {
    pub fn create(
        path: &Path,
        cfg: &RecordConfig,
        metadata: BTreeMap<String, String>,
    ) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
        }
        let file = File::create(path).with_context(|| format!("create {}", path.display()))?;
        let compression = match cfg.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::None => None,
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(cfg.chunk_kib * 1024))
            .profile("saferl")
            .library(concat!("saferl ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .with_context(|| format!("start MCAP {}", path.display()))?;
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "saferl".into(),
                metadata,
            })
            .context("MCAP metadata")?;
        Ok(McapRecorder {
            writer,
            path: path.to_path_buf(),
            channels: HashMap::new(),
            schemas: HashMap::new(),
            json_schemas: HashMap::new(),
            sequence: 0,
            flush_every: Duration::from_secs_f64(cfg.flush_every_s),
            last_flush: Instant::now(),
            counts: BTreeMap::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Channels so far (MCAP numbers them with 16 bits).
    pub fn channel_count(&self) -> usize {
        self.channels.len()
    }

    pub fn has_channel(&self, topic: &str) -> bool {
        self.channels.contains_key(topic)
    }

    fn channel(&mut self, topic: &str, kind: Kind, json: bool) -> Result<u16> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let schema = if json {
            match self.json_schemas.get(&kind) {
                Some(&s) => s,
                None => {
                    let data = serde_json::to_vec(&json_schema(kind))?;
                    let s = self
                        .writer
                        .add_schema(kind.type_name(), "jsonschema", &data)
                        .context("MCAP schema")?;
                    self.json_schemas.insert(kind, s);
                    s
                }
            }
        } else {
            match self.schemas.get(&kind) {
                Some(&s) => s,
                None => {
                    let s = self
                        .writer
                        .add_schema(
                            kind.type_name(),
                            SCHEMA_ENCODING,
                            schema_text(kind).as_bytes(),
                        )
                        .context("MCAP schema")?;
                    self.schemas.insert(kind, s);
                    s
                }
            }
        };
        let encoding = if json { "json" } else { BINARY_ENCODING };
        let id = self
            .writer
            .add_channel(schema, topic, encoding, &BTreeMap::new())
            .with_context(|| format!("MCAP channel {topic}"))?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    fn write_raw(
        &mut self,
        topic: &str,
        kind: Kind,
        json: bool,
        data: &[u8],
        log_time: u64,
    ) -> Result<()> {
        let channel_id = self.channel(topic, kind, json)?;
        self.sequence = self.sequence.wrapping_add(1);
        self.writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence: self.sequence,
                    log_time,
                    publish_time: log_time,
                },
                data,
            )
            .with_context(|| format!("MCAP write {topic}"))?;
        *self.counts.entry(topic.to_string()).or_default() += 1;
        Ok(())
    }

    /// Record one validated message (and its JSON mirror, if it has one).
    pub fn write(
        &mut self,
        key: &str,
        bytes: &[u8],
        msg: &AnyMessage,
        log_time: u64,
    ) -> Result<()> {
        let (kind, _) = wire::peek_kind(bytes).map_err(|e| anyhow!("{e}"))?;
        self.write_raw(key, kind, false, bytes, log_time)?;
        if let Some(json) = json_mirror(msg) {
            let topic = format!("{key}{JSON_SUFFIX}");
            self.write_raw(&topic, kind, true, &serde_json::to_vec(&json)?, log_time)?;
        }
        if self.last_flush.elapsed() >= self.flush_every {
            self.flush()?;
        }
        Ok(())
    }

    /// Close the current chunk and push it to the file.
    pub fn flush(&mut self) -> Result<()> {
        self.writer.flush().context("MCAP flush")?;
        self.last_flush = Instant::now();
        Ok(())
    }

    /// Write the summary and footer. Returns message counts per channel.
    pub fn finish(mut self) -> Result<BTreeMap<String, u64>> {
        self.writer.finish().context("MCAP finish")?;
        Ok(self.counts)
    }
}

/// One message read back from a recording.
#[derive(Clone, Debug)]
pub struct RecordedMessage {
    pub topic: String,
    pub encoding: String,
    pub schema: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// A recording read back; a file cut off mid-write yields every message up
/// to its last complete chunk, and `truncated` says what was wrong at the
/// end; a corrupt chunk in the middle is skipped (`skipped` says which) and
/// what follows it is read.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    pub messages: Vec<RecordedMessage>,
    pub metadata: BTreeMap<String, String>,
    pub truncated: Option<String>,
    /// Parts skipped and read past: corrupt chunks in the middle of the file.
    pub skipped: Vec<String>,
}

/// What a scan of a recording finds besides its messages: its metadata,
/// what was wrong at the end of a file cut off mid-write, and the corrupt
/// chunks it read past.
#[derive(Clone, Debug, Default)]
pub struct Scanned {
    pub metadata: BTreeMap<String, String>,
    pub truncated: Option<String>,
    pub skipped: Vec<String>,
}

/// MCAP records to messages, whichever way the file is read: channels by
/// id, from the summary when the file was finished (a chunk lost in the
/// middle may have held a channel's record) and as the file declares them;
/// a chunk read whole or skipped whole.
struct Records<'v> {
    /// Stop at the metadata (it comes first).
    metadata_only: bool,
    done: bool,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, (String, String, String)>,
    scanned: Scanned,
    visit: &'v mut dyn FnMut(RecordedMessage) -> ControlFlow<()>,
}

impl<'v> Records<'v> {
    fn new(
        visit: &'v mut dyn FnMut(RecordedMessage) -> ControlFlow<()>,
        summary: Option<mcap::Summary>,
    ) -> Self {
        let mut channels = HashMap::new();
        for (id, c) in summary.iter().flat_map(|s| &s.channels) {
            let schema = c
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            channels.insert(*id, (c.topic.clone(), c.message_encoding.clone(), schema));
        }
        Records {
            metadata_only: false,
            done: false,
            schemas: HashMap::new(),
            channels,
            scanned: Scanned::default(),
            visit,
        }
    }

    fn take(&mut self, r: mcap::records::Record<'_>) {
        use mcap::records::Record;
        match r {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                self.channels
                    .insert(c.id, (c.topic, c.message_encoding, schema));
            }
            Record::Message { header, data } => match self.channels.get(&header.channel_id) {
                Some((topic, encoding, schema)) => {
                    let m = RecordedMessage {
                        topic: topic.clone(),
                        encoding: encoding.clone(),
                        schema: schema.clone(),
                        log_time: header.log_time,
                        data: data.into_owned(),
                    };
                    if (self.visit)(m).is_break() {
                        self.done = true;
                    }
                }
                None => self.scanned.skipped.push(format!(
                    "a message on channel {}, whose record was lost",
                    header.channel_id
                )),
            },
            Record::Metadata(m) if m.name == "saferl" => {
                self.scanned.metadata = m.metadata;
                self.done = self.metadata_only;
            }
            _ => {}
        }
    }

    /// Record `i` of the data section.
    fn top(&mut self, i: usize, r: mcap::records::Record<'_>) {
        match r {
            mcap::records::Record::Chunk { header, data } => {
                // A corrupt chunk (its compression or checksum broken) costs
                // its own messages, not the ones after it.
                let records: Result<Vec<_>, _> =
                    mcap::read::ChunkReader::new(header, &data).and_then(|c| c.collect());
                match records {
                    Ok(records) => {
                        for r in records {
                            if self.done {
                                break;
                            }
                            self.take(r);
                        }
                    }
                    Err(e) => self
                        .scanned
                        .skipped
                        .push(format!("chunk (record {i}): {e}")),
                }
            }
            r => self.take(r),
        }
    }

    fn finish(self) -> Scanned {
        let s = self.scanned;
        if !s.skipped.is_empty() {
            tracing::warn!(
                "{} unreadable parts skipped: {}",
                s.skipped.len(),
                s.skipped.join("; ")
            );
        }
        s
    }
}

impl Recording {
    /// The whole file in memory; [`Recording::scan`] streams it instead.
    pub fn read(path: &Path) -> Result<Self> {
        let mut messages = Vec::new();
        let scanned = Self::scan(path, |m| {
            messages.push(m);
            ControlFlow::Continue(())
        })?;
        Ok(Recording::of(messages, scanned))
    }

    fn of(messages: Vec<RecordedMessage>, s: Scanned) -> Self {
        Recording {
            messages,
            metadata: s.metadata,
            truncated: s.truncated,
            skipped: s.skipped,
        }
    }

    /// Every message of the file at `path` to `visit`, in order, until it
    /// breaks, read a chunk at a time (memory bounded by a chunk, whatever
    /// the file's size); a file cut off mid-write yields every message up
    /// to its last complete chunk, a corrupt chunk is skipped and what
    /// follows is read.
    pub fn scan(
        path: &Path,
        mut visit: impl FnMut(RecordedMessage) -> ControlFlow<()>,
    ) -> Result<Scanned> {
        Self::scan_inner(path, &mut visit, false)
    }

    /// The metadata of the file at `path`, reading only its first records.
    pub fn scan_metadata(path: &Path) -> Result<BTreeMap<String, String>> {
        Ok(Self::scan_inner(path, &mut |_| ControlFlow::Continue(()), true)?.metadata)
    }

    fn scan_inner(
        path: &Path,
        visit: &mut dyn FnMut(RecordedMessage) -> ControlFlow<()>,
        metadata_only: bool,
    ) -> Result<Scanned> {
        use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
        use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};
        use std::io::{Read, Seek};
        let open = || File::open(path).with_context(|| format!("read {}", path.display()));
        // The summary, when the file was finished (a failure to read one is none).
        let summary = (!metadata_only).then(|| -> Result<Option<mcap::Summary>> {
            let mut file = open()?;
            let mut reader = SummaryReader::new();
            while let Some(event) = reader.next_event() {
                match event? {
                    SummaryReadEvent::ReadRequest(n) => {
                        let read = file.read(reader.insert(n))?;
                        reader.notify_read(read);
                    }
                    SummaryReadEvent::SeekRequest(to) => reader.notify_seeked(file.seek(to)?),
                }
            }
            Ok(reader.finish())
        });
        let summary = summary.and_then(|s| s.ok().flatten());
        let mut file = std::io::BufReader::with_capacity(1 << 20, open()?);
        let mut records = Records::new(visit, summary);
        records.metadata_only = metadata_only;
        // Chunks whole, to skip a corrupt one; no record over 1 GiB (a
        // corrupt length must not allocate; saferl's messages are at most
        // 128 MiB).
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_emit_chunks(true)
                .with_record_length_limit(1 << 30),
        );
        let mut i = 0;
        while let Some(event) = reader.next_event().filter(|_| !records.done) {
            match event {
                Ok(LinearReadEvent::ReadRequest(n)) => {
                    let read = file
                        .read(reader.insert(n))
                        .with_context(|| format!("read {}", path.display()))?;
                    reader.notify_read(read);
                }
                Ok(LinearReadEvent::Record { data, opcode }) => {
                    match mcap::parse_record(opcode, data) {
                        Ok(r) => records.top(i, r),
                        Err(e) => {
                            records.scanned.truncated = Some(e.to_string());
                            break;
                        }
                    }
                    i += 1;
                }
                Err(e) if i == 0 => return Err(anyhow!("not an MCAP file: {e}")),
                Err(e) => {
                    records.scanned.truncated = Some(e.to_string());
                    break;
                }
            }
        }
        Ok(records.finish())
    }

    /// A recording held in memory (what [`Recording::read`] gives for a file).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let mut messages = Vec::new();
        let mut visit = |m| {
            messages.push(m);
            ControlFlow::Continue(())
        };
        let summary = mcap::Summary::read(bytes).ok().flatten();
        let mut records = Records::new(&mut visit, summary);
        let reader = mcap::read::LinearReader::new_with_options(
            bytes,
            mcap::read::Options::IgnoreEndMagic.into(),
        )
        .map_err(|e| anyhow!("not an MCAP file: {e}"))?;
        for (i, r) in reader.enumerate() {
            match r {
                Ok(r) => records.top(i, r),
                Err(e) => {
                    records.scanned.truncated = Some(e.to_string());
                    break;
                }
            }
        }
        let scanned = records.finish();
        Ok(Recording::of(messages, scanned))
    }

    /// The raw (wire) messages, decoded; JSON mirrors are skipped.
    pub fn decoded(
        &self,
    ) -> impl Iterator<Item = (&RecordedMessage, Result<AnyMessage, wire::WireError>)> {
        self.messages
            .iter()
            .filter(|m| m.encoding == BINARY_ENCODING)
            .map(|m| (m, wire::decode_any(&m.data)))
    }

    /// Messages per channel, in first-seen order.
    pub fn channel_counts(&self) -> Vec<(String, u64)> {
        let mut order: Vec<String> = Vec::new();
        let mut counts: HashMap<&str, u64> = HashMap::new();
        for m in &self.messages {
            let c = counts.entry(&m.topic).or_insert_with(|| {
                order.push(m.topic.clone());
                0
            });
            *c += 1;
        }
        order
            .into_iter()
            .map(|t| {
                let n = counts[t.as_str()];
                (t, n)
            })
            .collect()
    }
}

/// Statistics of a finished recorder.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RecorderReport {
    pub path: PathBuf,
    pub messages: u64,
    pub rejected: u64,
    pub rejected_by_cause: BTreeMap<&'static str, u64>,
    pub channels: BTreeMap<String, u64>,
    /// Why the recording stopped before the run did (a full disk), if it did.
    pub error: Option<String>,
}

/// The networks the learner publishes for actors and planners to act on:
/// recorded only from one of the run's learners.
const LEARNER_NETS: [&str; 4] = ["actor", "q1", "q2", "dynamics"];

/// What the recorder checks beyond a message's own validity: actor ids agree
/// with their keys, and an actor's transitions have the dimensions its spec
/// announced. An actor publishes its spec before its first batch (and the
/// recorder asks for the specs already out when it starts), so transitions
/// from an actor without a spec are not the actor's: rejected. A planner's
/// imagined transitions must fit the run's environment (any actor's spec).
/// A stop must come from one of the run's learners, a stop (and nothing
/// else) on the stop key, weights to act on from one of them too (or
/// before any has been seen: a learner's first weights can overtake its
/// token, and a recording keeps them), an acknowledgement on its actor's
/// key. An acknowledgement of more steps than the recorder has seen from
/// its actor waits for them ([`Consistency::held`]): the actor's
/// batch may come the long way round, and one that never comes was forged.
struct Consistency {
    dims: HashMap<u32, (usize, usize)>,
    imagined: String,
    learners: saferl_bus::Learners,
    stop_key: String,
    /// The keys of the networks roles act on, stamped by the learner.
    learner_weights: Vec<String>,
    /// Each actor's batches following one another.
    streams: saferl_wire::stream::ActorStreams,
    /// Env steps of each actor's recorded transitions.
    steps: HashMap<u32, u64>,
    /// Acknowledgements ahead of their actor's steps: (key, payload, message).
    held: Vec<(String, Vec<u8>, AnyMessage)>,
}

/// The actor and steps an acknowledgement covers.
fn acked(msg: &AnyMessage) -> Option<(u32, u64)> {
    match msg {
        AnyMessage::Control(Control::Ack {
            actor,
            consumed_steps,
            ..
        }) => Some((*actor, *consumed_steps)),
        _ => None,
    }
}

/// The rejection of an acknowledgement whose steps never came.
fn never_sent(actor: u32, steps: u64) -> wire::WireError {
    wire::WireError::Unauthorised(format!(
        "an acknowledgement of {steps} steps of actor {actor}, never sent"
    ))
}

/// Most bytes of received messages waiting to be written.
pub const MAX_QUEUED_BYTES: usize = 512 << 20;

/// Most channels in one recording (MCAP's ids are 16 bits; a run uses
/// about eight per actor).
pub const MAX_CHANNELS: usize = 16_384;

/// Most acknowledgements held back at once; beyond, new ones are rejected.
const MAX_HELD: usize = 4096;

impl Consistency {
    fn check(&mut self, key: &str, msg: &AnyMessage) -> Result<(), wire::WireError> {
        match msg {
            AnyMessage::Spec(s) => {
                Keys::check_actor(key, s.actor)?;
                self.streams.check_actor(s.actor)?;
                self.dims.insert(s.actor, (s.env.obs_dim, s.env.act_dim));
            }
            AnyMessage::Transitions(b) if key.starts_with(&self.imagined) => {
                match self.dims.values().next() {
                    Some(&(od, ad)) => b.check_dims(od, ad)?,
                    None => {
                        return Err(wire::WireError::Dimensions(
                            "imagined transitions before any actor's spec".into(),
                        ))
                    }
                }
            }
            AnyMessage::Transitions(b) => {
                Keys::check_actor(key, b.actor)?;
                match self.dims.get(&b.actor) {
                    Some(&(od, ad)) => b.check_dims(od, ad)?,
                    None => {
                        return Err(wire::WireError::Dimensions(format!(
                            "transitions from actor {} before its spec",
                            b.actor
                        )))
                    }
                }
                self.streams.admit(b)?;
            }
            AnyMessage::Episode(e) => {
                Keys::check_actor(key, e.actor)?;
                self.streams.check_actor(e.actor)?;
            }
            AnyMessage::Control(Control::Stop { learner, .. }) => {
                if key != self.stop_key {
                    return Err(wire::WireError::Unauthorised(format!("a stop on {key}")));
                }
                self.learners.check(*learner)?
            }
            AnyMessage::Control(c) if key == self.stop_key => {
                return Err(wire::WireError::Unauthorised(format!(
                    "{} on the stop key",
                    c.name()
                )))
            }
            AnyMessage::Control(Control::Ack { actor, .. }) => Keys::check_actor(key, *actor)?,
            AnyMessage::Weights(saferl_wire::Weights { learner, .. })
            | AnyMessage::Model(saferl_wire::ModelWeights { learner, .. })
                if self.learner_weights.iter().any(|k| k == key) =>
            {
                self.learners.check_unless_none_seen(*learner)?
            }
            _ => {}
        }
        Ok(())
    }
}

impl Consistency {
    /// Whether `msg`, checked, must wait: an acknowledgement of steps not
    /// yet recorded is held (or rejected when too many are).
    fn hold(&mut self, key: &str, bytes: &[u8], msg: &AnyMessage) -> Result<bool, wire::WireError> {
        let Some((actor, steps)) = acked(msg) else {
            return Ok(false);
        };
        if steps <= self.steps.get(&actor).copied().unwrap_or(0) {
            return Ok(false);
        }
        if self.held.len() >= MAX_HELD {
            return Err(never_sent(actor, steps));
        }
        self.held
            .push((key.to_string(), bytes.to_vec(), msg.clone()));
        Ok(true)
    }

    /// After `msg` was recorded: the held acknowledgements its steps cover.
    fn release(&mut self, key: &str, msg: &AnyMessage) -> Vec<(String, Vec<u8>, AnyMessage)> {
        let AnyMessage::Transitions(b) = msg else {
            return vec![];
        };
        if key.starts_with(&self.imagined) {
            return vec![];
        }
        let steps = self.steps.entry(b.actor).or_default();
        *steps = (*steps).max(b.env_steps);
        let steps = *steps;
        if self.held.is_empty() {
            return vec![];
        }
        let (ready, wait) = std::mem::take(&mut self.held)
            .into_iter()
            .partition(|h| acked(&h.2).is_some_and(|(a, s)| a == b.actor && s <= steps));
        self.held = wait;
        ready
    }
}

/// The recorder role: every sample under the run's key space into one MCAP
/// file, until a `control/stop` message (plus a short quiet period) or `stop`.
/// `record.weights_every`: which network weights the recorder keeps.
struct WeightsThinning {
    every: u64,
    last: HashMap<String, u64>,
}

impl WeightsThinning {
    fn new(every: u64) -> Self {
        WeightsThinning {
            every: every.max(1),
            last: HashMap::new(),
        }
    }

    /// Whether to record `msg` on `key`: everything but network weights, and
    /// those at least `every` versions past the last one kept on the key,
    /// or below it (a restarted learner counts its versions anew).
    fn keep(&mut self, key: &str, msg: &AnyMessage) -> bool {
        let AnyMessage::Weights(w) = msg else {
            return true;
        };
        if self.every == 1 {
            return true;
        }
        let due = self
            .last
            .get(key)
            .is_none_or(|&v| w.version >= v.saturating_add(self.every) || w.version < v);
        if due {
            self.last.insert(key.to_string(), w.version);
        }
        due
    }
}

/// What the recorder knows of the run besides its `record` table.
pub struct RecorderRun {
    /// Set to stop (Ctrl-C); the learner's stop stops it too.
    pub stop: Arc<AtomicBool>,
    /// Told once it listens.
    pub ready: Option<mpsc::Sender<()>>,
    /// `run.learner_gone_s`: the learner gone this long ends the recording.
    pub learner_gone: Duration,
    /// `run.actors`, and the most transitions a batch holds (`Config::max_batch_len`).
    pub actors: u32,
    pub max_batch: usize,
    /// `run.env_steps`.
    pub budget: u64,
}

pub fn run_recorder(
    session: &Session,
    keys: &Keys,
    cfg: &RecordConfig,
    path: &Path,
    metadata: BTreeMap<String, String>,
    run: RecorderRun,
) -> Result<RecorderReport> {
    let RecorderRun {
        stop,
        ready,
        learner_gone,
        actors,
        max_batch,
        budget,
    } = run;
    // Before the subscription, so that the learner is known by its first stop.
    let learners = saferl_bus::Learners::watch(session, &keys.alive_any(Role::Learner))?;
    let presence = learners.clone();
    let (tx, rx) = mpsc::channel::<(String, Vec<u8>, u64)>();
    let specs_tx = tx.clone();
    let copies = keys.consumed();
    let rejects = Rejects::new();
    // What waits to be written, in bytes: beyond MAX_QUEUED_BYTES a flood
    // is dropped and counted, not held in memory.
    let queued = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let (q, r) = (queued.clone(), rejects.clone());
    let specs_queued = queued.clone();
    let sub = session
        .declare_subscriber(keys.all())
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            if key == copies {
                return; // the actors' batches, recorded as they came
            }
            let n = sample.payload().len();
            if q.fetch_add(n, Ordering::SeqCst) + n > MAX_QUEUED_BYTES {
                q.fetch_sub(n, Ordering::SeqCst);
                r.reject(
                    key,
                    &wire::WireError::Overload(format!(
                        "the recorder's queue holds {MAX_QUEUED_BYTES} bytes"
                    )),
                );
                return;
            }
            let _ = tx.send((
                key.to_string(),
                sample.payload().to_bytes().into_owned(),
                now_ns(),
            ));
        })
        .wait()
        .map_err(|e| anyhow!("subscribe {}: {e}", keys.all()))?;
    // A recorder that joins a running run: the specs already announced.
    session
        .get(keys.specs())
        .callback(move |reply| {
            if let Ok(sample) = reply.result() {
                // Counted as the subscriber's are (a few specs: never over the bound).
                specs_queued.fetch_add(sample.payload().len(), Ordering::SeqCst);
                let _ = specs_tx.send((
                    sample.key_expr().as_str().to_string(),
                    sample.payload().to_bytes().into_owned(),
                    now_ns(),
                ));
            }
        })
        .timeout(Duration::from_secs(2))
        .wait()
        .map_err(|e| anyhow!("query {}: {e}", keys.specs()))?;
    let _alive =
        saferl_bus::declare_alive(session, keys.alive(saferl_wire::keys::Role::Recorder, 0))?;
    let mut recorder = McapRecorder::create(path, cfg, metadata)?;
    if let Some(r) = ready {
        let _ = r.send(());
    }
    let mut consistency = Consistency {
        dims: HashMap::new(),
        imagined: keys.all_imagined().trim_end_matches('*').to_string(),
        learners,
        stop_key: keys.stop(),
        learner_weights: LEARNER_NETS.iter().map(|n| keys.weights(n)).collect(),
        // A recorder may join a resumed run: each stream starts where its first batch is.
        streams: saferl_wire::stream::ActorStreams::new(actors, max_batch, false, budget),
        steps: HashMap::new(),
        held: Vec::new(),
    };
    let mut thinning = WeightsThinning::new(cfg.weights_every);
    let mut messages = 0u64;
    // Decode, check, record; whether it was the learner's stop.
    let mut take = |recorder: &mut McapRecorder, key: &str, bytes: &[u8], t: u64| -> Result<bool> {
        queued.fetch_sub(bytes.len(), Ordering::SeqCst);
        // A message and its JSON mirror may open two channels.
        if !recorder.has_channel(key) && recorder.channel_count() + 2 > MAX_CHANNELS {
            let e = wire::WireError::Overload(format!("{MAX_CHANNELS} channels recorded"));
            rejects.reject(key, &e);
            return Ok(false);
        }
        let msg = match wire::decode_any(bytes).and_then(|m| {
            consistency.check(key, &m)?;
            Ok(m)
        }) {
            Ok(msg) => msg,
            Err(e) => {
                rejects.reject(key, &e);
                return Ok(false);
            }
        };
        match consistency.hold(key, bytes, &msg) {
            Ok(true) => return Ok(false),
            Ok(false) => {}
            Err(e) => {
                rejects.reject(key, &e);
                return Ok(false);
            }
        }
        if !thinning.keep(key, &msg) {
            return Ok(false);
        }
        recorder.write(key, bytes, &msg, t)?;
        messages += 1;
        for (k, b, m) in consistency.release(key, &msg) {
            recorder.write(&k, &b, &m, t)?;
            messages += 1;
        }
        Ok(key == consistency.stop_key && matches!(msg, AnyMessage::Control(Control::Stop { .. })))
    };
    let mut stopping_since: Option<Instant> = None;
    let quiet = Duration::from_millis(500);
    // Writing until the run's stop (or its learner's end); an error here is
    // the file's (a full disk), not the run's.
    let mut record = || -> Result<()> {
        loop {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok((key, bytes, t)) => {
                    if take(&mut recorder, &key, &bytes, t)? || stopping_since.is_some() {
                        stopping_since = Some(Instant::now());
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    if recorder.last_flush.elapsed() >= recorder.flush_every {
                        recorder.flush()?;
                    }
                    if stopping_since.is_some_and(|s| s.elapsed() >= quiet) {
                        return Ok(());
                    }
                    // A learner killed sends no stop: its token's end is the run's.
                    if stop.load(Ordering::Relaxed) || presence.gone_for_longer_than(learner_gone) {
                        // Drain what already arrived, then stop.
                        while let Ok((key, bytes, t)) = rx.try_recv() {
                            take(&mut recorder, &key, &bytes, t)?;
                        }
                        return Ok(());
                    }
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
            }
        }
    };
    let recorded = record();
    // Acknowledgements of steps that never came were not the learner's.
    for (key, _, msg) in std::mem::take(&mut consistency.held) {
        if let Some((actor, steps)) = acked(&msg) {
            rejects.reject(&key, &never_sent(actor, steps));
        }
    }
    drop(sub);
    let path = recorder.path().to_path_buf();
    let counts = recorder.counts.clone();
    let (channels, error) = match recorded.and_then(|()| recorder.finish()) {
        Ok(channels) => (channels, None),
        Err(e) => {
            // The run goes on without a recording; what the file holds
            // reads up to its last complete chunk.
            let error = format!("{e:#}");
            tracing::error!(
                "recording {}: {error}: the run goes on unrecorded; the file reads up to its \
                 last complete chunk",
                path.display()
            );
            (counts, Some(error))
        }
    };
    Ok(RecorderReport {
        path,
        messages,
        rejected: rejects.total(),
        rejected_by_cause: rejects.by_cause(),
        channels,
        error,
    })
}

/// Whether `topic` is under a run's `control/` keys (`saferl/<run>/control/...`:
/// stop, acknowledgements, collection and evaluation requests).
pub fn is_control_topic(topic: &str) -> bool {
    let mut parts = topic.splitn(4, '/');
    matches!(
        (parts.next(), parts.next(), parts.next()),
        (Some("saferl"), Some(_), Some("control"))
    )
}

/// Whether a recorded message is a control message: on a `control/` key
/// or of kind `Control`.
fn is_control(m: &RecordedMessage) -> bool {
    is_control_topic(&m.topic) || matches!(wire::peek_kind(&m.data), Ok((Kind::Control, _)))
}

/// The wire messages a replay republishes (the JSON mirrors never), and how
/// many control messages it leaves out unless `with_control`.
pub fn replayed_messages(
    recording: &Recording,
    with_control: bool,
) -> (Vec<&RecordedMessage>, u64) {
    let mut dropped = 0;
    let kept = recording
        .messages
        .iter()
        .filter(|m| m.encoding == BINARY_ENCODING)
        .filter(|m| {
            let control = is_control(m);
            if control && !with_control {
                dropped += 1;
            }
            with_control || !control
        })
        .collect();
    (kept, dropped)
}

/// What [`replay`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct ReplayCounts {
    /// Messages published.
    pub sent: u64,
    /// Control messages left out (replayed only with `with_control`).
    pub control_dropped: u64,
}

/// Republish a run's recorded wire messages (the run folder or segment at
/// `path`, streamed: a chunk in memory at a time) onto zenoh, at recorded
/// pace scaled by `speed` (None: as fast as possible). `rename` maps the
/// recorded run prefix to another (replay into a new run name). Control
/// messages (stop, acknowledgements, collection and evaluation requests)
/// are left out unless `with_control`, so that a replay never stops or
/// steers a live run. With them the replay stands in for the recorded
/// learners: it holds a liveliness token for each one its control messages
/// name (found by a first pass), since the roles of a run take stops and
/// acknowledgements only from learners they have seen join.
pub fn replay(
    session: &Session,
    path: &Path,
    speed: Option<f64>,
    rename: Option<(String, String)>,
    with_control: bool,
    stop: &AtomicBool,
) -> Result<(ReplayCounts, Scanned)> {
    let renamed = |topic: &str| match &rename {
        Some((from, to)) if topic.starts_with(from.as_str()) => {
            format!("{to}{}", &topic[from.len()..])
        }
        _ => topic.to_string(),
    };
    let mut learners = std::collections::BTreeSet::new();
    if with_control {
        Recording::scan_run(path, |m| {
            if let Some((prefix, _)) = m.topic.split_once("/control/") {
                if let Ok(Control::Stop { learner, .. } | Control::Ack { learner, .. }) =
                    wire::decode::<Control>(&m.data)
                {
                    learners.insert(renamed(&format!("{prefix}/alive/learner/{learner}")));
                }
            }
            ControlFlow::Continue(())
        })?;
    }
    let _tokens = learners
        .into_iter()
        .map(|key| saferl_bus::declare_alive(session, key))
        .collect::<Result<Vec<_>>>()?;
    let start = Instant::now();
    let mut first = None;
    let mut counts = ReplayCounts::default();
    let mut failed = None;
    let (scanned, _) = Recording::scan_run(path, |m| {
        if stop.load(Ordering::Relaxed) {
            return ControlFlow::Break(());
        }
        if m.encoding != BINARY_ENCODING {
            return ControlFlow::Continue(());
        }
        if !with_control && is_control(&m) {
            counts.control_dropped += 1;
            return ControlFlow::Continue(());
        }
        let first = *first.get_or_insert(m.log_time);
        if let Some(speed) = speed {
            let due =
                Duration::from_nanos(((m.log_time.saturating_sub(first)) as f64 / speed) as u64);
            let now = start.elapsed();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        let topic = renamed(&m.topic);
        if let Err(e) = session
            .put(topic.clone(), m.data)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
        {
            failed = Some(anyhow!("replay put {topic}: {e}"));
            return ControlFlow::Break(());
        }
        counts.sent += 1;
        ControlFlow::Continue(())
    })?;
    match failed {
        Some(e) => Err(e),
        None => Ok((counts, scanned)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use saferl_wire::{EpisodeSummary, Metrics};

    fn episode(i: u64) -> EpisodeSummary {
        EpisodeSummary {
            actor: 0,
            episode: i,
            env_index: 0,
            ret: -100.0 - i as f64,
            cost: 0.0,
            length: 200,
            env_steps: 200 * (i + 1),
            policy_version: i,
            terminated: false,
        }
    }

    fn write_file(path: &Path, n: u64, flush_each: bool) {
        let cfg = RecordConfig {
            chunk_kib: 1,
            ..Default::default()
        };
        let mut r =
            McapRecorder::create(path, &cfg, BTreeMap::from([("run".into(), "t".into())])).unwrap();
        for i in 0..n {
            let e = episode(i);
            let bytes = wire::encode(&e);
            r.write("saferl/t/episode/0", &bytes, &AnyMessage::Episode(e), i)
                .unwrap();
            let m = Metrics {
                role: "learner".into(),
                id: 0,
                env_steps: i,
                updates: i,
                wall_s: 0.0,
                values: vec![("loss".into(), 1.0 / (i + 1) as f64)],
            };
            r.write(
                "saferl/t/metrics/learner/0",
                &wire::encode(&m),
                &AnyMessage::Metrics(m),
                i,
            )
            .unwrap();
            if flush_each {
                r.flush().unwrap();
            }
        }
        r.finish().unwrap();
    }

    /// A replay leaves out every control message (stop, acknowledgements,
    /// collection and evaluation requests) unless asked for them, and counts them.
    #[test]
    fn replay_leaves_control_messages_out_unless_asked() {
        let dir = std::env::temp_dir().join(format!("saferl-ctl-{}", std::process::id()));
        let path = dir.join("c.mcap");
        let mut r = McapRecorder::create(&path, &RecordConfig::default(), BTreeMap::new()).unwrap();
        let e = episode(0);
        r.write(
            "saferl/t/episode/0",
            &wire::encode(&e),
            &AnyMessage::Episode(e),
            0,
        )
        .unwrap();
        let controls = [
            (
                "saferl/t/control/stop",
                Control::Stop {
                    reason: "done".into(),
                    learner: 7,
                },
            ),
            (
                "saferl/t/control/ack/0",
                Control::Ack {
                    actor: 0,
                    consumed_steps: 50,
                    weights_version: 1,
                    learner: 7,
                },
            ),
            (
                "saferl/t/control/collect",
                Control::Collect {
                    weights_version: 1,
                    steps: 100,
                },
            ),
            // A control message off the control keys is still one.
            (
                "saferl/t/misc",
                Control::Stop {
                    reason: "odd".into(),
                    learner: 7,
                },
            ),
        ];
        for (key, c) in controls {
            r.write(key, &wire::encode(&c), &AnyMessage::Control(c), 1)
                .unwrap();
        }
        r.finish().unwrap();
        let rec = Recording::read(&path).unwrap();
        let (kept, dropped) = replayed_messages(&rec, false);
        assert_eq!(dropped, 4);
        let topics: Vec<&str> = kept.iter().map(|m| m.topic.as_str()).collect();
        assert_eq!(
            topics,
            ["saferl/t/episode/0"],
            "JSON mirrors are not replayed"
        );
        let (all, none) = replayed_messages(&rec, true);
        assert_eq!((all.len(), none), (5, 0));
        assert!(is_control_topic("saferl/t/control/eval"));
        assert!(is_control_topic("saferl/t/control"));
        assert!(!is_control_topic("saferl/t/controls/x"));
        assert!(!is_control_topic("saferl/control/exp/0"));
        assert!(!is_control_topic("other/t/control/stop"));
        std::fs::remove_dir_all(dir).ok();
    }

    /// With `weights_every = 3`, versions 1..=10 of a net keep 1, 4, 7, 10,
    /// each key on its own; other messages are always kept.
    #[test]
    fn weights_are_thinned_by_version_per_key() {
        let weights = |version: u64| {
            AnyMessage::Weights(saferl_wire::Weights {
                net: "actor".into(),
                version,
                learner: 7,
                spec: saferl_num::nn::MlpSpec::new(
                    vec![1, 1],
                    saferl_num::nn::Activation::Relu,
                    saferl_num::nn::Activation::Identity,
                ),
                params: vec![0.0, 0.0],
                head: None,
                trained_steps: 0,
                updates: 0,
            })
        };
        let mut thin = WeightsThinning::new(3);
        let kept = |thin: &mut WeightsThinning, key: &str| -> Vec<u64> {
            (1..=10).filter(|&v| thin.keep(key, &weights(v))).collect()
        };
        assert_eq!(kept(&mut thin, "saferl/t/weights/actor"), vec![1, 4, 7, 10]);
        assert_eq!(kept(&mut thin, "saferl/t/weights/q1"), vec![1, 4, 7, 10]);
        // A restarted learner's versions start again below: thinned anew.
        assert_eq!(kept(&mut thin, "saferl/t/weights/actor"), vec![1, 4, 7, 10]);
        let episode = AnyMessage::Episode(EpisodeSummary {
            actor: 0,
            episode: 0,
            env_index: 0,
            ret: 0.0,
            cost: 0.0,
            length: 1,
            env_steps: 1,
            policy_version: 0,
            terminated: true,
        });
        assert!(thin.keep("saferl/t/episode/0", &episode));
        let mut all = WeightsThinning::new(1);
        assert_eq!(kept(&mut all, "saferl/t/weights/actor").len(), 10);
    }

    #[test]
    fn writes_channels_mirrors_and_metadata() {
        let dir = std::env::temp_dir().join(format!("saferl-rec-{}", std::process::id()));
        let path = dir.join("a.mcap");
        write_file(&path, 20, false);
        let rec = Recording::read(&path).unwrap();
        assert!(rec.truncated.is_none(), "{:?}", rec.truncated);
        assert_eq!(rec.metadata.get("run").map(String::as_str), Some("t"));
        let counts: BTreeMap<String, u64> = rec.channel_counts().into_iter().collect();
        assert_eq!(counts["saferl/t/episode/0"], 20);
        assert_eq!(counts["saferl/t/episode/0/json"], 20);
        assert_eq!(counts["saferl/t/metrics/learner/0/json"], 20);
        let returns: Vec<f64> = rec
            .decoded()
            .filter_map(|(_, m)| match m {
                Ok(AnyMessage::Episode(e)) => Some(e.ret),
                _ => None,
            })
            .collect();
        assert_eq!(
            returns,
            (0..20).map(|i| -100.0 - i as f64).collect::<Vec<_>>()
        );
        let json: serde_json::Value = serde_json::from_slice(
            &rec.messages
                .iter()
                .find(|m| m.topic.ends_with("learner/0/json"))
                .unwrap()
                .data,
        )
        .unwrap();
        assert_eq!(json["values"]["loss"], 1.0);
        std::fs::remove_dir_all(dir).ok();
    }

    /// Cut a file at every length: reading never fails outright, and yields
    /// a prefix of the messages that grows with the length.
    /// A chunk broken in the middle of a finished file costs its own
    /// messages: those before and after it are read, and the skip is said.
    #[test]
    fn a_corrupt_chunk_in_the_middle_is_skipped_and_what_follows_is_read() {
        let dir = std::env::temp_dir().join(format!("saferl-corrupt-{}", std::process::id()));
        let path = dir.join("full.mcap");
        write_file(&path, 40, true);
        let mut bytes = std::fs::read(&path).unwrap();
        let complete = Recording::from_bytes(&bytes).unwrap();
        assert!(complete.skipped.is_empty());
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let chunks = &summary.chunk_indexes;
        assert!(chunks.len() >= 20, "{} chunks", chunks.len());
        let middle = &chunks[chunks.len() / 2];
        let lost = middle.message_index_offsets.len();
        let end = (middle.chunk_start_offset + middle.chunk_length) as usize;
        for b in &mut bytes[end - 12..end - 4] {
            *b ^= 0x5a;
        }
        let rec = Recording::from_bytes(&bytes).unwrap();
        assert_eq!(rec.skipped.len(), 1, "{:?}", rec.skipped);
        assert!(rec.truncated.is_none(), "{:?}", rec.truncated);
        assert!(rec.messages.len() < complete.messages.len());
        assert!(rec.messages.len() >= complete.messages.len() - 4 * lost.max(1));
        // The last episode, long after the broken chunk, is there.
        let last = complete.messages.last().unwrap();
        assert_eq!(rec.messages.last().unwrap().data, last.data);
        assert_eq!(rec.metadata, complete.metadata);
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn a_file_cut_off_mid_write_reads_up_to_its_last_complete_chunk() {
        let dir = std::env::temp_dir().join(format!("saferl-cut-{}", std::process::id()));
        let path = dir.join("full.mcap");
        write_file(&path, 30, true);
        let full = std::fs::read(&path).unwrap();
        let complete = Recording::from_bytes(&full).unwrap().messages.len();
        assert_eq!(complete, 120);
        let mut last = 0;
        let mut saw_partial = false;
        for cut in (8..full.len()).step_by(7) {
            let rec = Recording::from_bytes(&full[..cut]).unwrap();
            let n = rec.messages.len();
            assert!(n >= last, "cut at {cut}: {n} messages after {last}");
            // A cut that lands on a record boundary reads cleanly; any other is reported.
            if n > 0 && n < complete && rec.truncated.is_some() {
                saw_partial = true;
            }
            last = n;
        }
        assert!(saw_partial);
        // Just past the data section every message is there.
        assert!(last >= complete - 4);
        std::fs::remove_dir_all(dir).ok();
    }
}
