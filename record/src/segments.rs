//! A run's recording in segments, read as one run.
//!
//! A run folder holds `recording.mcap`. A run resumed from a checkpoint
//! never rewrites it: it writes the next segment beside it,
//! `recording-1.mcap`, then `recording-2.mcap`, ... (for a first segment
//! `<dir>/<stem>.<ext>`, segment k is `<dir>/<stem>-<k>.<ext>`). A resumed
//! segment's `saferl` metadata holds [`RESUMED_FROM`], a JSON object of each
//! actor's env steps at the checkpoint (`{"0": 1000, "1": 1000}`), and
//! [`SEGMENT`] = k.
//!
//! The run that crashed went on past its last checkpoint; what it recorded
//! after the resume point was superseded by the resumed run, so reading the
//! segments as one run drops it: from segment j, an actor-scoped message
//! (transitions on `exp/<actor>`, an episode summary, an actor's metrics, an
//! acknowledgement of an actor's steps) whose env steps exceed some later
//! segment's `resumed_from[actor]`, and any other message with a total
//! env-step count (metrics, weights' and models' `trained_steps`,
//! evaluation requests and evaluations) above the sum of a later segment's
//! `resumed_from`. Messages without a step count are kept.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};

use saferl_wire::{self as wire, AnyMessage, Control, TransitionBatch};

use crate::{RecordedMessage, Recording, Scanned, BINARY_ENCODING, JSON_SUFFIX};

/// Metadata key of a resumed segment: each actor's env steps at the checkpoint.
pub const RESUMED_FROM: &str = "resumed_from";
/// Metadata key of a resumed segment: its number k (the first segment has none).
pub const SEGMENT: &str = "segment";
/// The first segment's file name in a run folder.
pub const RECORDING_FILE: &str = "recording.mcap";

/// `(stem, extension)` of a first segment (`recording.mcap` -> `("recording", Some("mcap"))`).
fn stem_and_ext(first: &Path) -> (String, Option<String>) {
    let stem = first
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ext = first.extension().map(|e| e.to_string_lossy().into_owned());
    (stem, ext)
}

fn segment_name(stem: &str, ext: Option<&str>, k: u64) -> String {
    match ext {
        Some(e) => format!("{stem}-{k}.{e}"),
        None => format!("{stem}-{k}"),
    }
}

/// k if `name` is `<stem>-<k>[.<ext>]` with k >= 1 written in plain digits.
fn segment_number(name: &str, stem: &str, ext: Option<&str>) -> Option<u64> {
    let base = match ext {
        Some(e) => name.strip_suffix(e)?.strip_suffix('.')?,
        None => name,
    };
    let digits = base.strip_prefix(stem)?.strip_prefix('-')?;
    if digits.is_empty() || digits.starts_with('0') || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The first segment of the run that `path` names: `path/recording.mcap`
/// for a run folder; for a later segment `<stem>-<k>.<ext>` whose first
/// segment `<stem>.<ext>` exists, that one; else `path` itself.
pub fn first_segment(path: &Path) -> PathBuf {
    if path.is_dir() {
        return path.join(RECORDING_FILE);
    }
    let (Some(name), Some(ext)) = (
        path.file_name().and_then(|n| n.to_str()),
        path.extension().and_then(|e| e.to_str()),
    ) else {
        return path.to_path_buf();
    };
    let base = &name[..name.len() - ext.len() - 1];
    if let Some((stem, _)) = base.rsplit_once('-') {
        if segment_number(name, stem, Some(ext)).is_some() {
            let first = path.with_file_name(format!("{stem}.{ext}"));
            if first.is_file() {
                return first;
            }
        }
    }
    path.to_path_buf()
}

/// Segment paths of the run whose first segment is `first`, in order (first
/// included), existing files only.
pub fn segment_paths(first: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if first.is_file() {
        out.push(first.to_path_buf());
    }
    let (stem, ext) = stem_and_ext(first);
    let parent = first.parent().unwrap_or(Path::new(""));
    let listing = if parent.as_os_str().is_empty() {
        Path::new(".")
    } else {
        parent
    };
    let mut later: Vec<(u64, PathBuf)> = std::fs::read_dir(listing)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let name = entry.file_name().into_string().ok()?;
            let k = segment_number(&name, &stem, ext.as_deref())?;
            let path = parent.join(&name);
            path.is_file().then_some((k, path))
        })
        .collect();
    later.sort();
    out.extend(later.into_iter().map(|(_, p)| p));
    out
}

/// Where the next segment of that run goes: `first` itself while it does
/// not exist, else `<stem>-<k>.<ext>` one past the last segment there.
pub fn next_segment_path(first: &Path) -> PathBuf {
    next_segment(first).0
}

/// [`next_segment_path`] and its number k (0: the first segment).
fn next_segment(first: &Path) -> (PathBuf, u64) {
    if !first.exists() {
        return (first.to_path_buf(), 0);
    }
    let (stem, ext) = stem_and_ext(first);
    let last = segment_paths(first)
        .iter()
        .filter_map(|p| segment_number(p.file_name()?.to_str()?, &stem, ext.as_deref()))
        .max()
        .unwrap_or(0);
    let k = last + 1;
    (
        first.with_file_name(segment_name(&stem, ext.as_deref(), k)),
        k,
    )
}

/// The segment a run resumed where the learner had consumed `resumed_from`
/// (actor id -> env steps) records into, after those of the run whose first
/// segment is `first`; its `segment` and `resumed_from` entries go into
/// `metadata`.
pub fn resumed_segment(
    first: &Path,
    resumed_from: &BTreeMap<u32, u64>,
    metadata: &mut BTreeMap<String, String>,
) -> PathBuf {
    let (path, k) = next_segment(first);
    metadata.insert(SEGMENT.into(), k.to_string());
    metadata.insert(
        RESUMED_FROM.into(),
        serde_json::to_string(resumed_from).expect("a map of numbers is JSON"),
    );
    path
}

/// A segment's `resumed_from`: actor id -> env steps at the checkpoint
/// (`None` for a segment that did not resume).
pub fn resumed_from(metadata: &BTreeMap<String, String>) -> Result<Option<BTreeMap<u32, u64>>> {
    let Some(text) = metadata.get(RESUMED_FROM) else {
        return Ok(None);
    };
    let value: serde_json::Value = serde_json::from_str(text)
        .with_context(|| format!("metadata `{RESUMED_FROM}` is not JSON: {text:?}"))?;
    let object = value.as_object().ok_or_else(|| {
        anyhow!("metadata `{RESUMED_FROM}` must map actor ids to env steps, got {text}")
    })?;
    let mut out = BTreeMap::new();
    for (actor, steps) in object {
        let id: u32 = actor.parse().map_err(|_| {
            anyhow!("metadata `{RESUMED_FROM}`: {actor:?} is no actor id (in {text})")
        })?;
        let steps = steps
            .as_u64()
            .or_else(|| steps.as_str().and_then(|s| s.parse().ok()))
            .ok_or_else(|| {
                anyhow!("metadata `{RESUMED_FROM}`: actor {actor}'s steps {steps} are no count")
            })?;
        out.insert(id, steps);
    }
    Ok(Some(out))
}

/// The actor of an `saferl/<run>/exp/<actor>` topic.
fn exp_actor(topic: &str) -> Option<u32> {
    let mut parts = topic.split('/');
    match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some("saferl"), Some(_), Some("exp"), Some(id)) if parts.next().is_none() => {
            id.parse().ok()
        }
        _ => None,
    }
}

/// What env-step count a message carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Steps {
    /// One actor's env steps.
    Actor(u32, u64),
    /// Env steps over all actors.
    Total(u64),
    None,
}

fn steps_of_message(topic: &str, msg: &AnyMessage) -> Steps {
    match msg {
        AnyMessage::Transitions(b) => match exp_actor(topic) {
            Some(_) => Steps::Actor(b.actor, b.env_steps),
            // A planner's imagined transitions count no env steps.
            None => Steps::None,
        },
        AnyMessage::Episode(e) => Steps::Actor(e.actor, e.env_steps),
        AnyMessage::Metrics(m) if m.role == "actor" => Steps::Actor(m.id, m.env_steps),
        AnyMessage::Metrics(m) => Steps::Total(m.env_steps),
        AnyMessage::Weights(w) => Steps::Total(w.trained_steps),
        AnyMessage::Model(w) => Steps::Total(w.trained_steps),
        AnyMessage::EvalRequest(r) => Steps::Total(r.env_steps),
        AnyMessage::Evaluation(e) => Steps::Total(e.env_steps),
        AnyMessage::Control(Control::Ack {
            actor,
            consumed_steps,
            ..
        }) => Steps::Actor(*actor, *consumed_steps),
        _ => Steps::None,
    }
}

/// The same for a JSON mirror (episode summaries and metrics).
fn steps_of_json(data: &[u8]) -> Steps {
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(data) else {
        return Steps::None;
    };
    let (Some(steps), actor, id) = (
        v.get("env_steps").and_then(|s| s.as_u64()),
        v.get("actor").and_then(|a| a.as_u64()),
        v.get("id").and_then(|a| a.as_u64()),
    ) else {
        return Steps::None;
    };
    match (actor, v.get("role").and_then(|r| r.as_str()), id) {
        (Some(a), _, _) => Steps::Actor(a as u32, steps),
        (None, Some("actor"), Some(id)) => Steps::Actor(id as u32, steps),
        _ => Steps::Total(steps),
    }
}

fn steps_of(m: &RecordedMessage) -> Steps {
    if m.encoding == BINARY_ENCODING {
        match wire::decode_any(&m.data) {
            Ok(msg) => steps_of_message(&m.topic, &msg),
            Err(_) => Steps::None,
        }
    } else if m.encoding == "json" && m.topic.ends_with(JSON_SUFFIX) {
        steps_of_json(&m.data)
    } else {
        Steps::None
    }
}

/// Where a segment's messages stop counting: the least resume point of the
/// segments after it, per actor and in total.
#[derive(Clone, Debug, Default)]
struct Cutoff {
    per_actor: BTreeMap<u32, u64>,
    total: Option<u64>,
}

impl Cutoff {
    fn add(&mut self, resumed: &BTreeMap<u32, u64>) {
        for (&a, &s) in resumed {
            let c = self.per_actor.entry(a).or_insert(s);
            *c = (*c).min(s);
        }
        let sum: u64 = resumed.values().sum();
        self.total = Some(self.total.map_or(sum, |t| t.min(sum)));
    }

    fn is_empty(&self) -> bool {
        self.per_actor.is_empty() && self.total.is_none()
    }

    fn supersedes(&self, steps: Steps) -> bool {
        match steps {
            Steps::Actor(a, s) => self.per_actor.get(&a).is_some_and(|&c| s > c),
            Steps::Total(s) => self.total.is_some_and(|c| s > c),
            Steps::None => false,
        }
    }
}

/// What reading a run's segments found.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RunSegments {
    /// The segment files, in order.
    pub paths: Vec<PathBuf>,
    /// Messages dropped as superseded by a later segment (JSON mirrors included).
    pub superseded: u64,
}

impl Recording {
    /// A run's segments read as one recording (path: a run folder holding
    /// recording.mcap, or a first segment file; a later segment file also
    /// works by finding its first). Metadata: the first segment's.
    /// `truncated`: any segment's.
    pub fn read_run(path: &Path) -> Result<Recording> {
        Ok(Self::read_run_segments(path)?.0)
    }

    /// Every actor's transitions of a run (as [`Recording::transition_batches`]
    /// of [`Recording::read_run`]), streamed: only the batches are held.
    pub fn run_transitions(path: &Path) -> Result<Vec<TransitionBatch>> {
        let mut batches = Vec::new();
        Self::scan_run(path, |m| {
            batches.extend(m.actor_transitions());
            ControlFlow::Continue(())
        })?;
        Ok(batches)
    }

    /// The metadata of a run's first segment (its first records only).
    pub fn run_metadata(path: &Path) -> Result<BTreeMap<String, String>> {
        Recording::scan_metadata(&first_segment(path))
    }

    /// [`read_run`](Self::read_run), and which segments it read and how
    /// many messages it dropped as superseded.
    pub fn read_run_segments(path: &Path) -> Result<(Recording, RunSegments)> {
        let mut messages = Vec::new();
        let (scanned, segments) = Self::scan_run(path, |m| {
            messages.push(m);
            ControlFlow::Continue(())
        })?;
        Ok((Recording::of(messages, scanned), segments))
    }

    /// [`read_run_segments`](Self::read_run_segments) streamed: every
    /// message of the run to `visit` (until it breaks), segment after
    /// segment, what a later segment supersedes left out, a chunk in memory
    /// at a time.
    pub fn scan_run(
        path: &Path,
        mut visit: impl FnMut(RecordedMessage) -> ControlFlow<()>,
    ) -> Result<(Scanned, RunSegments)> {
        let first = first_segment(path);
        let paths = segment_paths(&first);
        if paths.is_empty() {
            // The error names the file that is missing.
            Recording::scan_metadata(&first)?;
            return Err(anyhow!("no recording at {}", first.display()));
        }
        // Where each later segment resumed, from its metadata (its first records).
        let resumes = paths
            .iter()
            .map(|p| {
                resumed_from(&Recording::scan_metadata(p)?).with_context(|| p.display().to_string())
            })
            .collect::<Result<Vec<_>>>()?;
        let many = paths.len() > 1;
        let mut out = Scanned::default();
        let mut truncated = Vec::new();
        let mut superseded = 0;
        let mut stopped = false;
        for (j, path) in paths.iter().enumerate() {
            if stopped {
                break;
            }
            let mut cutoff = Cutoff::default();
            for r in resumes[j + 1..].iter().flatten() {
                cutoff.add(r);
            }
            let scanned = Recording::scan(path, |m| {
                if !cutoff.is_empty() && cutoff.supersedes(steps_of(&m)) {
                    superseded += 1;
                    return ControlFlow::Continue(());
                }
                let flow = visit(m);
                stopped = flow.is_break();
                flow
            })?;
            if j == 0 {
                out.metadata = scanned.metadata;
            }
            let named = |s: String| match many {
                true => format!("{}: {s}", path.display()),
                false => s,
            };
            truncated.extend(scanned.truncated.map(&named));
            out.skipped.extend(scanned.skipped.into_iter().map(&named));
        }
        if !truncated.is_empty() {
            out.truncated = Some(truncated.join("; "));
        }
        Ok((out, RunSegments { paths, superseded }))
    }

    /// Every TransitionBatch on an `exp/<actor>` topic (not `imagined`),
    /// decoded, in recorded order (batches that do not decode are skipped).
    pub fn transition_batches(&self) -> Vec<TransitionBatch> {
        self.messages
            .iter()
            .filter_map(RecordedMessage::actor_transitions)
            .collect()
    }
}

impl RecordedMessage {
    /// An actor's transitions, if this is a batch on an `exp/<actor>` topic
    /// (not `imagined`) that decodes.
    pub fn actor_transitions(&self) -> Option<TransitionBatch> {
        (self.encoding == BINARY_ENCODING && exp_actor(&self.topic).is_some())
            .then(|| wire::decode::<TransitionBatch>(&self.data).ok())
            .flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::McapRecorder;
    use saferl_core::config::RecordConfig;
    use saferl_wire::{ActorSpec, EnvSpec, EpisodeSummary, Metrics};

    const BATCH: u64 = 50;

    fn temp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("saferl-seg-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn spec(actor: u32) -> ActorSpec {
        ActorSpec {
            actor,
            num_envs: 1,
            seed: 0,
            env: EnvSpec {
                name: "pendulum".into(),
                obs_dim: 3,
                act_dim: 1,
                obs_low: vec![-1.0; 3],
                obs_high: vec![1.0; 3],
                act_low: vec![-2.0],
                act_high: vec![2.0],
                horizon: 200,
                has_cost: false,
            },
        }
    }

    /// A batch of `BATCH` rows ending at `env_steps`; row rewards encode
    /// (actor, step) so that the merged rows can be checked one by one.
    fn batch(actor: u32, env_steps: u64) -> TransitionBatch {
        let mut b = TransitionBatch::new(actor, 3, 1);
        for s in env_steps - BATCH + 1..=env_steps {
            let r = -(actor as f32 * 1e4 + s as f32);
            b.push(&[0.0; 3], &[0.0], r, 0.0, &[0.0; 3], false, false, 0, 0);
        }
        b.seq = env_steps / BATCH - 1;
        b.env_steps = env_steps;
        b
    }

    fn put<M: wire::Message>(r: &mut McapRecorder, key: &str, msg: M, wrap: fn(M) -> AnyMessage) {
        let bytes = wire::encode(&msg);
        r.write(key, &bytes, &wrap(msg), 0).unwrap();
    }

    /// One segment of a two-actor run: steps `from+1..=to` of each actor, an
    /// episode every 200 actor steps, learner metrics every batch (total
    /// steps), actor metrics, one imagined batch, specs.
    fn write_segment(path: &Path, from: u64, to: u64, resumed: Option<(u64, &str)>) {
        let mut meta = BTreeMap::from([("run".to_string(), "t".to_string())]);
        if let Some((k, json)) = resumed {
            meta.insert(SEGMENT.into(), k.to_string());
            meta.insert(RESUMED_FROM.into(), json.to_string());
        }
        let cfg = RecordConfig {
            chunk_kib: 4,
            ..Default::default()
        };
        let mut r = McapRecorder::create(path, &cfg, meta).unwrap();
        for a in 0..2 {
            put(
                &mut r,
                &format!("saferl/t/spec/{a}"),
                spec(a),
                AnyMessage::Spec,
            );
        }
        let mut s = from + BATCH;
        while s <= to {
            for a in 0..2u32 {
                put(
                    &mut r,
                    &format!("saferl/t/exp/{a}"),
                    batch(a, s),
                    AnyMessage::Transitions,
                );
                if s.is_multiple_of(200) {
                    let e = EpisodeSummary {
                        actor: a,
                        episode: s / 200 - 1,
                        env_index: 0,
                        ret: s as f64,
                        cost: 0.0,
                        length: 200,
                        env_steps: s,
                        policy_version: 0,
                        terminated: false,
                    };
                    put(
                        &mut r,
                        &format!("saferl/t/episode/{a}"),
                        e,
                        AnyMessage::Episode,
                    );
                }
                let m = Metrics {
                    role: "actor".into(),
                    id: a,
                    env_steps: s,
                    updates: 0,
                    wall_s: 0.0,
                    values: vec![("steps_per_s".into(), 1.0)],
                };
                put(
                    &mut r,
                    &format!("saferl/t/metrics/actor/{a}"),
                    m,
                    AnyMessage::Metrics,
                );
            }
            let m = Metrics {
                role: "learner".into(),
                id: 0,
                env_steps: 2 * s,
                updates: s,
                wall_s: 0.0,
                values: vec![("loss".into(), 1.0)],
            };
            put(&mut r, "saferl/t/metrics/learner/0", m, AnyMessage::Metrics);
            s += BATCH;
        }
        let mut imagined = batch(0, BATCH);
        imagined.env_steps = u64::MAX / 2;
        put(
            &mut r,
            "saferl/t/imagined/0",
            imagined,
            AnyMessage::Transitions,
        );
        r.finish().unwrap();
    }

    /// (actor, step) of every transition row, from the rewards.
    fn rows(rec: &Recording) -> Vec<(u32, u64)> {
        rec.transition_batches()
            .iter()
            .flat_map(|b| b.reward.iter().map(|&r| (-r) as u64))
            .map(|v| ((v / 10_000) as u32, v % 10_000))
            .collect()
    }

    fn counts(rec: &Recording) -> BTreeMap<String, u64> {
        rec.channel_counts().into_iter().collect()
    }

    fn learner_steps(rec: &Recording) -> Vec<u64> {
        rec.decoded()
            .filter_map(|(m, d)| match d {
                Ok(AnyMessage::Metrics(x)) if m.topic.contains("learner") => Some(x.env_steps),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn paths_of_segments() {
        let dir = temp("paths");
        let first = dir.join("recording.mcap");
        assert_eq!(next_segment_path(&first), first);
        assert!(segment_paths(&first).is_empty());
        for name in [
            "recording.mcap",
            "recording-2.mcap",
            "recording-10.mcap",
            "recording-1.mcap",
            "recording-curve.png",
            "recording-x.mcap",
            "recording-01.mcap",
            "recording-3.mcap.tmp",
            "other-4.mcap",
        ] {
            std::fs::write(dir.join(name), b"").unwrap();
        }
        let names: Vec<String> = segment_paths(&first)
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            [
                "recording.mcap",
                "recording-1.mcap",
                "recording-2.mcap",
                "recording-10.mcap"
            ]
        );
        assert_eq!(next_segment_path(&first), dir.join("recording-11.mcap"));
        assert_eq!(first_segment(&dir), first);
        assert_eq!(first_segment(&dir.join("recording-2.mcap")), first);
        assert_eq!(first_segment(&first), first);
        // A `-k` file without a first segment beside it is a first segment.
        assert_eq!(
            first_segment(&dir.join("other-4.mcap")),
            dir.join("other-4.mcap")
        );
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn resumed_from_is_parsed_and_checked() {
        let meta = |v: &str| BTreeMap::from([(RESUMED_FROM.to_string(), v.to_string())]);
        assert_eq!(resumed_from(&BTreeMap::new()).unwrap(), None);
        assert_eq!(
            resumed_from(&meta(r#"{"0": 1000, "3": "250"}"#)).unwrap(),
            Some(BTreeMap::from([(0, 1000), (3, 250)]))
        );
        for bad in ["[1]", "{\"a\": 1}", "{\"0\": -1}", "nope"] {
            assert!(resumed_from(&meta(bad)).is_err(), "{bad}");
        }
    }

    /// Segment 0 ran to 1500 steps per actor (crashed; checkpoint at 1000),
    /// segment 1 resumed at 1000 and ran to 2000: the overlap 1001..=1500 of
    /// segment 0 is dropped, from every kind of message with a step count.
    #[test]
    fn two_segments_read_as_one_run_without_the_overlap() {
        let dir = temp("two");
        let first = dir.join("recording.mcap");
        write_segment(&first, 0, 1500, None);
        assert_eq!(next_segment_path(&first), dir.join("recording-1.mcap"));
        write_segment(
            &next_segment_path(&first),
            1000,
            2000,
            Some((1, r#"{"0": 1000, "1": 1000}"#)),
        );
        let (rec, seg) = Recording::read_run_segments(&dir).unwrap();
        assert_eq!(seg.paths, [first.clone(), dir.join("recording-1.mcap")]);
        assert!(rec.truncated.is_none(), "{:?}", rec.truncated);
        // The first segment's metadata.
        assert_eq!(rec.metadata.get("run").map(String::as_str), Some("t"));
        assert!(!rec.metadata.contains_key(RESUMED_FROM));

        // Every actor step 1..=2000 exactly once, in order.
        let rows = rows(&rec);
        for a in 0..2 {
            let steps: Vec<u64> = rows.iter().filter(|r| r.0 == a).map(|r| r.1).collect();
            assert_eq!(steps, (1..=2000).collect::<Vec<_>>(), "actor {a}");
        }
        let c = counts(&rec);
        assert_eq!(c["saferl/t/exp/0"], 2000 / BATCH);
        assert_eq!(c["saferl/t/exp/1"], 2000 / BATCH);
        // Episodes at 200, 400, ..., 2000: 1200 and 1400 of segment 0 are gone.
        assert_eq!(c["saferl/t/episode/0"], 10);
        assert_eq!(c["saferl/t/episode/0/json"], 10);
        assert_eq!(c["saferl/t/metrics/actor/1"], 2000 / BATCH);
        assert_eq!(c["saferl/t/metrics/actor/1/json"], 2000 / BATCH);
        // Learner metrics count total steps: kept up to 2000 in segment 0.
        let learner = learner_steps(&rec);
        assert_eq!(
            learner,
            (1..=2000 / BATCH)
                .map(|i| 2 * BATCH * i)
                .collect::<Vec<_>>()
        );
        assert_eq!(c["saferl/t/metrics/learner/0/json"], 2000 / BATCH);
        // No step count: kept from both segments.
        assert_eq!(c["saferl/t/spec/0"], 2);
        assert_eq!(c["saferl/t/imagined/0"], 2);
        // Dropped from segment 0: 10 batches, 2 episodes (+2 mirrors) and 10
        // actor metrics (+10 mirrors) per actor; 10 learner metrics (+10).
        assert_eq!(seg.superseded, 2 * (10 + 4 + 20) + 20);
        let all = Recording::read(&first).unwrap().messages.len()
            + Recording::read(&dir.join("recording-1.mcap"))
                .unwrap()
                .messages
                .len();
        assert_eq!(rec.messages.len() as u64 + seg.superseded, all as u64);

        // A later segment, or the first file, reads the same run.
        for p in [dir.join("recording-1.mcap"), first.clone()] {
            let again = Recording::read_run(&p).unwrap();
            assert_eq!(again.messages.len(), rec.messages.len(), "{}", p.display());
        }
        // A single segment reads as before.
        let one = dir.join("one");
        write_segment(&one.join("recording.mcap"), 0, 500, None);
        let single = Recording::read_run(&one).unwrap();
        assert_eq!(
            single.messages.len(),
            Recording::read(&one.join("recording.mcap"))
                .unwrap()
                .messages
                .len()
        );
        std::fs::remove_dir_all(dir).ok();
    }

    /// Three segments, the third resuming before the second's end (and one
    /// actor behind the other): each earlier segment is cut at the least
    /// later resume point.
    #[test]
    fn every_later_resume_point_cuts_the_earlier_segments() {
        let dir = temp("three");
        let first = dir.join("recording.mcap");
        write_segment(&first, 0, 1500, None);
        write_segment(
            &dir.join("recording-1.mcap"),
            1000,
            2000,
            Some((1, r#"{"0": 1000, "1": 1000}"#)),
        );
        write_segment(
            &dir.join("recording-2.mcap"),
            1500,
            2500,
            Some((2, r#"{"0": 1500, "1": 1500}"#)),
        );
        let (rec, seg) = Recording::read_run_segments(&first).unwrap();
        assert_eq!(seg.paths.len(), 3);
        let rows = rows(&rec);
        for a in 0..2 {
            let steps: Vec<u64> = rows.iter().filter(|r| r.0 == a).map(|r| r.1).collect();
            assert_eq!(steps, (1..=2500).collect::<Vec<_>>(), "actor {a}");
        }
        let learner = learner_steps(&rec);
        assert_eq!(
            learner,
            (1..=2500 / BATCH)
                .map(|i| 2 * BATCH * i)
                .collect::<Vec<_>>()
        );
        let episodes: Vec<f64> = rec
            .decoded()
            .filter_map(|(_, m)| match m {
                Ok(AnyMessage::Episode(e)) if e.actor == 1 => Some(e.ret),
                _ => None,
            })
            .collect();
        assert_eq!(
            episodes,
            (1..=12).map(|i| 200.0 * i as f64).collect::<Vec<_>>()
        );
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn a_missing_run_is_an_error_that_names_the_file() {
        let dir = temp("missing");
        let err = Recording::read_run(&dir).unwrap_err().to_string();
        assert!(err.contains("recording.mcap"), "{err}");
        std::fs::remove_dir_all(dir).ok();
    }
}
