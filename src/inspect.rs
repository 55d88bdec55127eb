//! `saferl inspect`, `saferl replay` and `saferl compare`: reading
//! recordings back. Each reads a run's segments as one run (a run folder,
//! its first segment or any later one: see `saferl_record::segments`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::plot::{line_chart, smooth, Series};
use anyhow::{anyhow, Result};
use saferl_record::{replay as replay_recording, RecordedMessage, Recording, BINARY_ENCODING};
use saferl_wire::AnyMessage;
use serde_json::json;
use zenoh::Wait;

use crate::common::{net_options, stop_flag};
use crate::NetArgs;

/// What a recording says about training, in recorded order.
#[derive(Default)]
pub struct Curves {
    /// (total env steps when it ended, return) per episode.
    pub episodes: Vec<(f64, f64)>,
    /// Episode lengths, costs and the policy versions that finished them,
    /// in the same order.
    pub lengths: Vec<u64>,
    pub costs: Vec<f64>,
    pub versions: Vec<u64>,
    /// (env steps, mean evaluation return).
    pub evals: Vec<(f64, f64)>,
    pub undecodable: u64,
    /// Each actor's env steps at its last episode.
    actor_steps: BTreeMap<u32, u64>,
}

pub fn curves(rec: &Recording) -> Curves {
    let mut c = Curves::default();
    for m in &rec.messages {
        c.add(m);
    }
    c
}

impl Curves {
    /// One recorded message more, in recorded order (JSON mirrors ignored).
    pub fn add(&mut self, m: &RecordedMessage) {
        if m.encoding != BINARY_ENCODING {
            return;
        }
        match saferl_wire::decode_any(&m.data) {
            Ok(AnyMessage::Episode(e)) => {
                self.actor_steps.insert(e.actor, e.env_steps);
                let total: u64 = self.actor_steps.values().sum();
                self.episodes.push((total as f64, e.ret));
                self.lengths.push(e.length);
                self.costs.push(e.cost);
                self.versions.push(e.policy_version);
            }
            // Evaluations come from the evaluator, or from a learner that
            // evaluated inline (no evaluator in the run).
            Ok(AnyMessage::Metrics(m)) if m.role == "learner" || m.role == "evaluator" => {
                if let Some(v) = m.get("eval_return_mean") {
                    self.evals.push((m.env_steps as f64, v));
                }
            }
            Ok(_) => {}
            Err(_) => self.undecodable += 1,
        }
    }
}

/// What `inspect` counts of a recording, message by message: it never
/// holds the recording, so a file of any size reads in a chunk's memory.
#[derive(Default)]
struct Tally {
    /// Messages per channel, in first-seen order, with encoding and schema.
    channels: Vec<(String, u64, String, String)>,
    index: std::collections::HashMap<String, usize>,
    transitions: usize,
    curves: Curves,
}

impl Tally {
    fn add(&mut self, m: RecordedMessage) {
        let i = match self.index.get(&m.topic) {
            Some(&i) => i,
            None => {
                let i = self.channels.len();
                self.index.insert(m.topic.clone(), i);
                self.channels
                    .push((m.topic.clone(), 0, m.encoding.clone(), m.schema.clone()));
                i
            }
        };
        self.channels[i].1 += 1;
        // Decoded once: a batch is no episode or metric for the curves.
        match m.actor_transitions() {
            Some(b) => self.transitions += b.len(),
            None => self.curves.add(&m),
        }
    }
}

pub fn inspect(file: &Path, json_out: bool, plot: Option<&Path>) -> Result<()> {
    let mut tally = Tally::default();
    let (rec, segments) = Recording::scan_run(file, |m| {
        tally.add(m);
        std::ops::ControlFlow::Continue(())
    })?;
    let Tally {
        channels,
        transitions,
        curves: c,
        ..
    } = tally;
    let plot_path: PathBuf = plot.map(Path::to_path_buf).unwrap_or_else(|| {
        // Next to the run's first segment.
        let first = &segments.paths[0];
        let stem = first
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("recording");
        first.with_file_name(format!("{stem}-curve.png"))
    });
    let title = rec
        .metadata
        .get("run")
        .map(|r| {
            format!(
                "{r} ({})",
                rec.metadata.get("env").cloned().unwrap_or_default()
            )
        })
        .unwrap_or_else(|| file.display().to_string());
    let mut series = vec![];
    if !c.episodes.is_empty() {
        series.push(Series {
            name: "episode return (mean of 10)".into(),
            points: smooth(&c.episodes, 10),
            markers: false,
            color: None,
        });
    }
    if !c.evals.is_empty() {
        series.push(Series {
            name: "evaluation return".into(),
            points: c.evals.clone(),
            markers: true,
            color: None,
        });
    }
    line_chart(&plot_path, &title, "env steps", "return", &series)?;
    let returns: Vec<f64> = c.episodes.iter().map(|e| e.1).collect();
    if json_out {
        let value = json!({
            "file": file,
            "segments": segments.paths,
            "superseded": segments.superseded,
            "truncated": rec.truncated,
            "skipped": rec.skipped,
            "metadata": rec.metadata.iter().filter(|(k, _)| *k != "config").collect::<BTreeMap<_, _>>(),
            "channels": channels.iter().map(|(k, n, encoding, schema)| json!({
                "key": k,
                "messages": n,
                "encoding": encoding,
                "schema": schema,
            })).collect::<Vec<_>>(),
            "transitions": transitions,
            "episodes": returns.len(),
            "episode_returns": returns,
            "episode_lengths": c.lengths,
            "episode_costs": c.costs,
            "eval": c.evals.iter().map(|(s, r)| json!({"env_steps": s, "return_mean": r})).collect::<Vec<_>>(),
            "undecodable": c.undecodable,
            "plot": plot_path,
        });
        say!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    say!("{}", file.display());
    if segments.paths.len() > 1 {
        say!(
            "  segments: {} ({}); {} superseded messages dropped",
            segments.paths.len(),
            segments
                .paths
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            segments.superseded
        );
    }
    if let Some(t) = &rec.truncated {
        say!("  note: the file ends early ({t}); read up to its last complete chunk");
    }
    for s in &rec.skipped {
        say!("  note: skipped an unreadable part ({s}) and read on past it");
    }
    for (k, v) in rec.metadata.iter().filter(|(k, _)| *k != "config") {
        say!("  {k}: {v}");
    }
    say!("  {:<48} {:>9}  encoding / schema", "channel", "messages");
    for (k, n, e, s) in &channels {
        say!("  {k:<48} {n:>9}  {e} / {s}");
    }
    say!("  transitions: {transitions}");
    if !returns.is_empty() {
        let last: Vec<f64> = returns[returns.len().saturating_sub(10)..].to_vec();
        say!(
            "  episodes: {} (returns: first {:.1}, best {:.1}, mean of last {} {:.1})",
            returns.len(),
            returns[0],
            returns.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            last.len(),
            last.iter().sum::<f64>() / last.len() as f64
        );
    }
    for (s, r) in &c.evals {
        say!("  evaluation at {s:.0} env steps: {r:.1}");
    }
    say!("  learning curve: {}", plot_path.display());
    Ok(())
}

pub fn replay(
    file: &Path,
    net: &NetArgs,
    speed: Option<f64>,
    run: Option<String>,
    with_control: bool,
) -> Result<()> {
    if let Some(s) = speed {
        if !(s.is_finite() && s > 0.0) {
            return Err(anyhow!("--speed {s}: must be a positive number"));
        }
    }
    let metadata = Recording::run_metadata(file)?;
    let rename = match run {
        Some(new) => {
            saferl_wire::keys::check_run_name(&new).map_err(|e| anyhow!("--run: {e}"))?;
            let old = metadata
                .get("run")
                .ok_or_else(|| anyhow!("the recording names no run; cannot rename it"))?;
            Some((format!("saferl/{old}/"), format!("saferl/{new}/")))
        }
        None => None,
    };
    let session = net_options(net).open()?;
    // Let subscribers that connect to us discover us before the first message.
    std::thread::sleep(std::time::Duration::from_millis(500));
    let (counts, scanned) =
        replay_recording(&session, file, speed, rename, with_control, &stop_flag())?;
    if let Some(t) = &scanned.truncated {
        say_err!("replay: the file ends early ({t}); replayed what it holds");
    }
    for s in &scanned.skipped {
        say_err!("replay: skipped an unreadable part ({s}); replayed what follows");
    }
    let control = if with_control {
        "control messages included".to_string()
    } else {
        format!(
            "{} control messages dropped (--with-control replays them)",
            counts.control_dropped
        )
    };
    say!(
        "replayed {} messages from {}; {control}",
        counts.sent,
        file.display()
    );
    session.close().wait().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// The training episodes' cost per policy version (at the env steps its
/// last episode ended), and the run's training summary against `limit`.
fn training_costs(
    c: &Curves,
    limit: f64,
) -> (Vec<(f64, f64)>, saferl_learner::training::TrainingSummary) {
    let mut t = saferl_learner::training::TrainingEpisodes::default();
    // The env steps at which each version's last episode ended.
    let mut ended: BTreeMap<u64, f64> = BTreeMap::new();
    for (i, &v) in c.versions.iter().enumerate() {
        t.add(v, c.episodes[i].1, c.costs[i]);
        let x = ended.entry(v).or_default();
        *x = x.max(c.episodes[i].0);
    }
    let points = t.mean_costs().map(|(v, cost)| (ended[&v], cost)).collect();
    (points, t.summary(Some(limit)))
}

/// The cost picture's path beside the return picture: `NAME-cost.EXT`.
fn cost_picture(out: &Path) -> PathBuf {
    let stem = out
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("compare");
    let ext = out.extension().and_then(|s| s.to_str()).unwrap_or("png");
    out.with_file_name(format!("{stem}-cost.{ext}"))
}

/// `saferl compare`: mean evaluation curve per group (and each run's
/// evaluations as markers), and when each run first reached `solved`.
/// With `cost_limit`, a second picture of the training episodes' cost per
/// policy version with the limit, and each run's unsafe fraction (policy
/// versions whose mean episode cost exceeds the limit, thesis Table 4.1).
pub fn compare(
    groups: &[String],
    out: &Path,
    title: &str,
    solved: Option<f64>,
    cost_limit: Option<f64>,
    json_out: bool,
) -> Result<()> {
    if let Some(d) = cost_limit {
        if !d.is_finite() {
            return Err(anyhow!("--cost-limit {d}: must be a number"));
        }
    }
    let mut cost_series = Vec::new();
    if groups.is_empty() {
        return Err(anyhow!(
            "compare needs at least one LABEL=RECORDING[,RECORDING...]"
        ));
    }
    let mut series = Vec::new();
    let mut rows = Vec::new();
    for (gi, g) in groups.iter().enumerate() {
        let (label, files) = g
            .split_once('=')
            .ok_or_else(|| anyhow!("{g:?}: expected LABEL=RECORDING[,RECORDING...]"))?;
        let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        let mut cost_by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        let mut runs = Vec::new();
        let mut markers = Vec::new();
        for f in files.split(',') {
            let rec = Recording::read_run(Path::new(f))?;
            let c = curves(&rec);
            let training = cost_limit.map(|d| training_costs(&c, d));
            if let Some((points, _)) = &training {
                for &(x, y) in points {
                    cost_by_step.entry(x as u64).or_default().push(y);
                }
            }
            let evals = c.evals;
            for &(x, y) in &evals {
                by_step.entry(x as u64).or_default().push(y);
                markers.push((x, y));
            }
            let first = solved.and_then(|t| evals.iter().find(|e| e.1 >= t).map(|e| e.0 as u64));
            let mut run = json!({
                "recording": f,
                "evals": evals.iter().map(|(s, r)| json!({"env_steps": s, "return_mean": r})).collect::<Vec<_>>(),
                "solved_at": first,
            });
            if let Some((_, t)) = &training {
                run["unsafe_fraction"] = json!(t.unsafe_fraction);
                run["cost_mean"] = json!(t.cost_mean);
                run["return_mean"] = json!(t.return_mean);
                run["iterations"] = json!(t.iterations);
            }
            runs.push(run);
        }
        if cost_limit.is_some() {
            cost_series.push(Series {
                name: format!("{label} (mean of {})", runs.len()),
                points: cost_by_step
                    .iter()
                    .map(|(s, v)| (*s as f64, v.iter().sum::<f64>() / v.len() as f64))
                    .collect(),
                markers: false,
                color: Some(gi),
            });
        }
        let mean: Vec<(f64, f64)> = by_step
            .iter()
            .map(|(s, v)| (*s as f64, v.iter().sum::<f64>() / v.len() as f64))
            .collect();
        series.push(Series {
            name: format!("{label} (mean of {})", runs.len()),
            points: mean.clone(),
            markers: false,
            color: Some(gi),
        });
        series.push(Series {
            name: format!("{label}, each run"),
            points: markers,
            markers: true,
            color: Some(gi),
        });
        rows.push(json!({"label": label, "mean": mean, "runs": runs}));
    }
    line_chart(out, title, "env steps", "evaluation return", &series)?;
    let cost_out = cost_picture(out);
    if let Some(d) = cost_limit {
        let x1 = cost_series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.0))
            .fold(1.0f64, f64::max);
        cost_series.push(Series {
            name: format!("cost limit {d}"),
            points: vec![(0.0, d), (x1, d)],
            markers: false,
            color: Some(5), // the palette's last: apart from the methods' first five
        });
        let title = format!("training episode cost per policy version (limit {d})");
        line_chart(&cost_out, &title, "env steps", "episode cost", &cost_series)?;
    }
    if json_out {
        say!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "plot": out,
                "cost_plot": cost_limit.map(|_| &cost_out),
                "groups": rows
            }))?
        );
    } else {
        for r in &rows {
            let solved_at: Vec<String> = r["runs"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| {
                    x["solved_at"]
                        .as_u64()
                        .map_or("-".into(), |s| s.to_string())
                })
                .collect();
            say!(
                "{}: solved at {}",
                r["label"].as_str().unwrap(),
                solved_at.join(", ")
            );
            if cost_limit.is_some() {
                let unsafe_fractions: Vec<String> = r["runs"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| format!("{:.3}", x["unsafe_fraction"].as_f64().unwrap_or(0.0)))
                    .collect();
                say!("  unsafe fraction {}", unsafe_fractions.join(", "));
            }
        }
        say!("picture: {}", out.display());
        if cost_limit.is_some() {
            say!("cost picture: {}", cost_out.display());
        }
    }
    Ok(())
}
