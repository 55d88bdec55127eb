//! `saferl export`: a run's data for numpy and pandas.
//!
//! Reads every segment of a run as one run (superseded steps dropped) and
//! writes into one folder:
//! - `transitions.npz` (one `.npy` per array, like `numpy.savez`) or
//!   `transitions.csv`: every transition an actor sent (`exp/<actor>`), in
//!   recorded order: `obs` [N, obs_dim], `action` [N, act_dim], `reward`,
//!   `cost`, `next_obs` [N, obs_dim] (f32), `terminated`, `truncated`
//!   (bool), `episode`, `policy_version` (u64), `actor` (u32) and
//!   `env_steps` (u64: the actor's env steps through that transition);
//! - `episodes.csv`: one row per episode summary;
//! - `metrics.csv`: every metric value in long format (role, id,
//!   env_steps, updates, wall_s, name, value).

use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::ops::ControlFlow;
use std::path::Path;

use anyhow::{anyhow, Context, Result};
use npyz::WriterBuilder;
use saferl_record::{Recording, BINARY_ENCODING};
use saferl_wire::{AnyMessage, TransitionBatch};

/// How `saferl export` writes transitions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// `transitions.npz` (numpy), beside `episodes.csv` and `metrics.csv`.
    Npz,
    /// `transitions.csv`, beside `episodes.csv` and `metrics.csv`.
    Csv,
    /// `episodes.csv` and `metrics.csv` alone (a long run's transitions are
    /// gigabytes; its tables are what a results script reads).
    None,
}

/// Every transition of a run as columns.
#[derive(Debug, Default)]
struct Transitions {
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    cost: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    episode: Vec<u64>,
    actor: Vec<u32>,
    policy_version: Vec<u64>,
    /// The actor's env steps through each row (each row is one env step and
    /// a batch's `env_steps` counts through its last row); `None` when a
    /// batch holds more rows than its count (not derivable).
    env_steps: Option<Vec<u64>>,
}

impl Transitions {
    fn len(&self) -> usize {
        self.reward.len()
    }

    /// `batches` in order; `dims`: the run's (obs_dim, act_dim) when known
    /// from an actor's spec, for a run without transitions.
    fn gather(batches: &[TransitionBatch], dims: Option<(usize, usize)>) -> Result<Self> {
        let (obs_dim, act_dim) = batches
            .first()
            .map(|b| (b.obs_dim, b.act_dim))
            .or(dims)
            .unwrap_or((0, 0));
        let n: usize = batches.iter().map(|b| b.len()).sum();
        let mut t = Transitions {
            obs_dim,
            act_dim,
            env_steps: Some(Vec::with_capacity(n)),
            ..Default::default()
        };
        for b in batches {
            if (b.obs_dim, b.act_dim) != (obs_dim, act_dim) {
                return Err(anyhow!(
                    "actor {} sent transitions of {} observations and {} actions, \
                     the run's first had {obs_dim} and {act_dim}",
                    b.actor,
                    b.obs_dim,
                    b.act_dim
                ));
            }
            let len = b.len();
            t.obs.extend_from_slice(&b.obs);
            t.action.extend_from_slice(&b.action);
            t.reward.extend_from_slice(&b.reward);
            t.cost.extend_from_slice(&b.cost);
            t.next_obs.extend_from_slice(&b.next_obs);
            t.terminated.extend_from_slice(&b.terminated);
            t.truncated.extend_from_slice(&b.truncated);
            t.episode.extend_from_slice(&b.episode);
            t.policy_version.extend_from_slice(&b.policy_version);
            t.actor.extend(std::iter::repeat_n(b.actor, len));
            match t.env_steps.as_mut() {
                Some(steps) if b.env_steps >= len as u64 => {
                    let first = b.env_steps - len as u64 + 1;
                    steps.extend(first..=b.env_steps);
                }
                _ => t.env_steps = None,
            }
        }
        Ok(t)
    }
}

/// A CSV field: quoted when it holds a comma, a quote or a line break.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn create(path: &Path) -> Result<BufWriter<File>> {
    File::create(path)
        .map(BufWriter::new)
        .with_context(|| format!("create {}", path.display()))
}

/// One array as `<name>.npy` in the archive (stored, as `numpy.savez` does).
fn npy<T, W>(zip: &mut zip::ZipWriter<W>, name: &str, shape: &[u64], data: &[T]) -> Result<()>
where
    T: npyz::AutoSerialize + Copy,
    W: Write + Seek,
{
    let bytes = std::mem::size_of_val(data) as u64 + 1024;
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .large_file(bytes >= u32::MAX as u64);
    zip.start_file(format!("{name}.npy"), options)
        .map_err(|e| anyhow!("npz entry {name}: {e}"))?;
    let mut buffered = BufWriter::new(&mut *zip);
    let mut w = npyz::WriteOptions::<T>::new()
        .default_dtype()
        .shape(shape)
        .writer(&mut buffered)
        .begin_nd()?;
    w.extend(data.iter().copied())?;
    w.finish()?;
    buffered.flush()?;
    Ok(())
}

fn write_npz(path: &Path, t: &Transitions) -> Result<()> {
    let mut zip = zip::ZipWriter::new(create(path)?);
    let (n, od, ad) = (t.len() as u64, t.obs_dim as u64, t.act_dim as u64);
    npy(&mut zip, "obs", &[n, od], &t.obs)?;
    npy(&mut zip, "action", &[n, ad], &t.action)?;
    npy(&mut zip, "reward", &[n], &t.reward)?;
    npy(&mut zip, "cost", &[n], &t.cost)?;
    npy(&mut zip, "next_obs", &[n, od], &t.next_obs)?;
    npy(&mut zip, "terminated", &[n], &t.terminated)?;
    npy(&mut zip, "truncated", &[n], &t.truncated)?;
    npy(&mut zip, "episode", &[n], &t.episode)?;
    npy(&mut zip, "actor", &[n], &t.actor)?;
    npy(&mut zip, "policy_version", &[n], &t.policy_version)?;
    if let Some(steps) = &t.env_steps {
        npy(&mut zip, "env_steps", &[n], steps)?;
    }
    zip.finish()
        .map_err(|e| anyhow!("finish {}: {e}", path.display()))?
        .flush()?;
    Ok(())
}

fn write_transitions_csv(path: &Path, t: &Transitions) -> Result<()> {
    let mut w = create(path)?;
    let (od, ad) = (t.obs_dim, t.act_dim);
    let mut header: Vec<String> = Vec::new();
    header.extend((0..od).map(|i| format!("obs_{i}")));
    header.extend((0..ad).map(|i| format!("action_{i}")));
    header.extend(["reward".into(), "cost".into()]);
    header.extend((0..od).map(|i| format!("next_obs_{i}")));
    header.extend(
        [
            "terminated",
            "truncated",
            "episode",
            "actor",
            "policy_version",
        ]
        .map(String::from),
    );
    if t.env_steps.is_some() {
        header.push("env_steps".into());
    }
    writeln!(w, "{}", header.join(","))?;
    let mut line = String::new();
    for i in 0..t.len() {
        use std::fmt::Write as _;
        line.clear();
        for x in &t.obs[i * od..(i + 1) * od] {
            write!(line, "{x},")?;
        }
        for x in &t.action[i * ad..(i + 1) * ad] {
            write!(line, "{x},")?;
        }
        write!(line, "{},{},", t.reward[i], t.cost[i])?;
        for x in &t.next_obs[i * od..(i + 1) * od] {
            write!(line, "{x},")?;
        }
        write!(
            line,
            "{},{},{},{},{}",
            t.terminated[i], t.truncated[i], t.episode[i], t.actor[i], t.policy_version[i]
        )?;
        if let Some(steps) = &t.env_steps {
            write!(line, ",{}", steps[i])?;
        }
        writeln!(w, "{line}")?;
    }
    w.flush()?;
    Ok(())
}

/// What the episodes and metrics tables hold.
struct Tables {
    episodes: u64,
    metric_values: u64,
    metric_messages: u64,
}

/// The episode and metric tables, written a message at a time.
struct TableWriter {
    episodes: BufWriter<File>,
    metrics: BufWriter<File>,
    counts: Tables,
}

impl TableWriter {
    fn create(episodes: &Path, metrics: &Path) -> Result<Self> {
        let (mut e, mut m) = (create(episodes)?, create(metrics)?);
        writeln!(
            e,
            "actor,episode,env_index,env_steps,return,cost,length,policy_version,terminated"
        )?;
        writeln!(m, "role,id,env_steps,updates,wall_s,name,value")?;
        Ok(TableWriter {
            episodes: e,
            metrics: m,
            counts: Tables {
                episodes: 0,
                metric_values: 0,
                metric_messages: 0,
            },
        })
    }

    fn add(&mut self, msg: &AnyMessage) -> Result<()> {
        let t = &mut self.counts;
        match msg {
            AnyMessage::Episode(x) => {
                writeln!(
                    self.episodes,
                    "{},{},{},{},{},{},{},{},{}",
                    x.actor,
                    x.episode,
                    x.env_index,
                    x.env_steps,
                    x.ret,
                    x.cost,
                    x.length,
                    x.policy_version,
                    x.terminated
                )?;
                t.episodes += 1;
            }
            AnyMessage::Metrics(x) => {
                let role = csv_field(&x.role);
                for (name, value) in &x.values {
                    writeln!(
                        self.metrics,
                        "{role},{},{},{},{},{},{value}",
                        x.id,
                        x.env_steps,
                        x.updates,
                        x.wall_s,
                        csv_field(name)
                    )?;
                    t.metric_values += 1;
                }
                t.metric_messages += 1;
            }
            _ => {}
        }
        Ok(())
    }

    fn finish(mut self) -> Result<Tables> {
        self.episodes.flush()?;
        self.metrics.flush()?;
        Ok(self.counts)
    }
}

/// Streamed: the tables are written as the recording is read, and only the
/// transitions are held (for their arrays).
pub fn export(file: &Path, out: &Path, format: Format) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("create {}", out.display()))?;
    let (episodes, metrics) = (out.join("episodes.csv"), out.join("metrics.csv"));
    let mut tables = TableWriter::create(&episodes, &metrics)?;
    let (mut dims, mut batches, mut failed) = (None, Vec::new(), None);
    let (scanned, segments) = Recording::scan_run(file, |m| {
        if format != Format::None {
            if let Some(b) = m.actor_transitions() {
                batches.push(b);
                return ControlFlow::Continue(());
            }
        }
        if m.encoding != BINARY_ENCODING {
            return ControlFlow::Continue(());
        }
        match saferl_wire::decode_any(&m.data) {
            Ok(AnyMessage::Spec(s)) => {
                dims.get_or_insert((s.env.obs_dim, s.env.act_dim));
            }
            Ok(msg) => {
                if let Err(e) = tables.add(&msg) {
                    failed = Some(e);
                    return ControlFlow::Break(());
                }
            }
            Err(_) => {}
        }
        ControlFlow::Continue(())
    })?;
    if let Some(e) = failed {
        return Err(e);
    }
    if let Some(t) = &scanned.truncated {
        say_err!("export: the recording ends early ({t}); exported what it holds");
    }
    let tables = tables.finish()?;
    let t = Transitions::gather(&batches, dims)?;
    let transitions = match format {
        Format::Npz => {
            let path = out.join("transitions.npz");
            write_npz(&path, &t)?;
            Some(path)
        }
        Format::Csv => {
            let path = out.join("transitions.csv");
            write_transitions_csv(&path, &t)?;
            Some(path)
        }
        Format::None => None,
    };
    let mut actors: Vec<u32> = t.actor.clone();
    actors.sort_unstable();
    actors.dedup();
    let superseded = if segments.superseded > 0 {
        format!(", {} superseded messages dropped", segments.superseded)
    } else {
        String::new()
    };
    say!(
        "exported {} ({} segment{}{superseded}) to {}",
        file.display(),
        segments.paths.len(),
        if segments.paths.len() == 1 { "" } else { "s" },
        out.display()
    );
    if let Some(path) = &transitions {
        say!(
            "  {}: {} transitions from {} actor{} (obs {}, action {}{})",
            path.display(),
            t.len(),
            actors.len(),
            if actors.len() == 1 { "" } else { "s" },
            t.obs_dim,
            t.act_dim,
            if t.env_steps.is_some() {
                ", env_steps"
            } else {
                "; env_steps not derivable, left out"
            }
        );
    }
    say!("  {}: {} episodes", episodes.display(), tables.episodes);
    say!(
        "  {}: {} values of {} metrics messages",
        metrics.display(),
        tables.metric_values,
        tables.metric_messages
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(actor: u32, env_steps: u64, rows: usize) -> TransitionBatch {
        let mut b = TransitionBatch::new(actor, 2, 1);
        for i in 0..rows {
            let x = i as f32;
            b.push(&[x, -x], &[0.5], x, 0.0, &[x, x], false, i == 1, 3, 7);
        }
        b.env_steps = env_steps;
        b
    }

    #[test]
    fn rows_carry_their_actor_and_env_steps() {
        let t =
            Transitions::gather(&[batch(0, 3, 3), batch(1, 2, 2), batch(0, 5, 2)], None).unwrap();
        assert_eq!(t.len(), 7);
        assert_eq!(t.actor, [0, 0, 0, 1, 1, 0, 0]);
        assert_eq!(t.env_steps.as_deref(), Some(&[1, 2, 3, 1, 2, 4, 5][..]));
        assert_eq!(t.obs.len(), 14);
        assert_eq!(t.truncated, [false, true, false, false, true, false, true]);
        // A count below the rows: not derivable.
        let t = Transitions::gather(&[batch(0, 3, 3), batch(0, 1, 2)], None).unwrap();
        assert!(t.env_steps.is_none());
        // Dimensions must agree.
        let mut odd = batch(0, 6, 1);
        odd.obs_dim = 1;
        odd.obs.truncate(1);
        odd.next_obs.truncate(1);
        assert!(Transitions::gather(&[batch(0, 3, 3), odd], None).is_err());
        let empty = Transitions::gather(&[], Some((3, 1))).unwrap();
        assert_eq!((empty.obs_dim, empty.act_dim, empty.len()), (3, 1, 0));
    }

    #[test]
    fn csv_fields_are_quoted_when_needed() {
        assert_eq!(csv_field("loss"), "loss");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
    }
}
