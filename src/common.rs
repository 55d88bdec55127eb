//! What every command shares: config loading, run folders, zenoh options,
//! Ctrl-C, CPU pinning, logging.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use anyhow::{anyhow, bail, Result};
use saferl_bus::NetOptions;
use saferl_core::config::Config;

use crate::{ExperimentArgs, NetArgs};

/// stderr that drops what it cannot write: tracing's own fallback on a
/// failed write is `eprintln!`, which panics once the reader of stderr (the
/// script that started the run) has gone, and a run must still finish its
/// recording, checkpoint and summary then.
struct LossyStderr;

impl std::io::Write for LossyStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let _ = std::io::stderr().write_all(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        let _ = std::io::stderr().flush();
        Ok(())
    }
}

pub fn init_tracing() {
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    use tracing_subscriber::{filter, EnvFilter, Layer as _};
    let levels = EnvFilter::try_from_env("SAFERL_LOG")
        .unwrap_or_else(|_| EnvFilter::new("warn,saferl=info"));
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(|| LossyStderr)
        .with_target(false)
        .with_filter(levels)
        .with_filter(filter::filter_fn(|meta| {
            !meta.is_event() || under_rate(meta)
        }));
    let _ = tracing_subscriber::registry().with(fmt).try_init();
}

/// Most lines one log statement writes per second.
const LINES_PER_SECOND: u32 = 20;

/// Whether an event of this log statement is within its rate: a peer that
/// makes some line be written per message it sends (zenoh logs an error
/// per message on a key it cannot resolve) must neither fill the disk nor,
/// through a full stderr pipe, block the zenoh thread that logs it.
fn under_rate(meta: &tracing::Metadata<'_>) -> bool {
    use std::collections::HashMap;
    static SEEN: std::sync::Mutex<Option<HashMap<tracing::callsite::Identifier, (u64, u32)>>> =
        std::sync::Mutex::new(None);
    let second = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let mut seen = SEEN.lock().unwrap_or_else(|e| e.into_inner());
    let entry = seen
        .get_or_insert_with(HashMap::new)
        .entry(meta.callsite())
        .or_insert((second, 0));
    if entry.0 != second {
        *entry = (second, 0);
    }
    entry.1 += 1;
    entry.1 <= LINES_PER_SECOND
}

/// The planner role's options for a LOOP run (`None` for a model-free one).
pub fn planner_options(
    config: &Config,
    keys: &saferl_wire::keys::Keys,
    id: u32,
    stop: Arc<AtomicBool>,
    ready: Option<std::sync::mpsc::Sender<()>>,
) -> Option<saferl_planner::PlannerOptions> {
    let l = config.mpc.as_ref()?;
    Some(saferl_planner::PlannerOptions {
        planner: config.planner(),
        env: config.env.name.clone(),
        keys: keys.clone(),
        id,
        stop,
        linger: std::time::Duration::from_secs_f64(l.linger_ms / 1e3),
        ready,
        learner_gone: std::time::Duration::from_secs_f64(config.run.learner_gone_s),
    })
}

/// The registered environments and algorithms, for config checks.
macro_rules! registered {
    () => {
        saferl_core::config::Registered {
            envs: &saferl_envs::names(),
            algos: &saferl_learner::agent::tables(),
        }
    };
}

/// The config file with every command-line override applied, in this order:
/// `--set` entries, then `--seed`, `--steps`, `--lockstep`, `--run`.
pub fn load_config(exp: &ExperimentArgs) -> Result<Config> {
    let mut overrides = exp.set.clone();
    if let Some(s) = exp.seed {
        overrides.push(format!("run.seed={s}"));
    }
    if let Some(s) = exp.steps {
        overrides.push(format!("run.env_steps={s}"));
    }
    if exp.lockstep {
        overrides.push("run.lockstep=true".into());
    }
    if exp.wait_for_learner {
        overrides.push(format!(
            "run.learner_gone_s={}",
            saferl_core::config::MAX_DURATION_S
        ));
    }
    if let Some(r) = &exp.run {
        overrides.push(format!("run.name=\"{r}\""));
    }
    if let Some(e) = &exp.expert {
        let path = toml::Value::String(e.display().to_string());
        overrides.push(format!("expert.path={path}"));
    }
    if let Some(i) = &exp.init {
        let path = toml::Value::String(i.display().to_string());
        overrides.push(format!("agent.init={path}"));
    }
    let config =
        Config::load(&exp.config, &overrides, registered!()).map_err(|e| anyhow!("{e}"))?;
    saferl_learner::agent::check_run(&config).map_err(|e| anyhow!("{e}"))?;
    check_against_env(&config)?;
    Ok(config)
}

/// What only the environment itself can tell about a config.
fn check_against_env(config: &Config) -> Result<()> {
    let p = config.planner();
    if config.plans() && p.cost_threshold.is_some() {
        let env = saferl_envs::make(&config.env.name).map_err(|e| anyhow!(e))?;
        if !env.spec().has_cost {
            return Err(anyhow!(
                "config key `planner.cost_threshold`: {} has no constraint cost; \
                 leave it unset",
                config.env.name
            ));
        }
        saferl_planner::Known::of_env(&config.env.name)
            .check(&p)
            .map_err(|e| anyhow!("{e} (env.name = {:?})", config.env.name))?;
    }
    Ok(())
}

/// `<out_dir>/<name>/<UTC time>-s<seed>`, or `--out`.
pub fn run_dir(config: &Config, exp: &ExperimentArgs) -> PathBuf {
    if let Some(o) = &exp.out {
        return o.clone();
    }
    if let Some(r) = &exp.resume {
        // A checkpoint folder is <run>/checkpoints/<name>.
        return match r.join(saferl_core::checkpoint::META_FILE).exists() {
            true => r.ancestors().nth(2).unwrap_or(r).to_path_buf(),
            false => r.clone(),
        };
    }
    Path::new(&config.run.out_dir)
        .join(&config.run.name)
        .join(format!("{}-s{}", utc_stamp(), config.run.seed))
}

/// YYYYmmdd-HHMMSS in UTC, without a date library.
fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

pub fn net_options(net: &NetArgs) -> NetOptions {
    NetOptions {
        mode: net.mode.clone(),
        listen: net.listen.clone(),
        connect: net.connect.clone(),
        config_file: net.zenoh_config.clone(),
        multicast: net.multicast,
    }
}

pub fn pin(cpu: Option<usize>) {
    if let Some(id) = cpu {
        if !core_affinity::set_for_current(core_affinity::CoreId { id }) {
            tracing::warn!("could not pin to CPU {id}");
        }
    }
}

/// A flag set by Ctrl-C or SIGTERM; the handler is installed once per process.
pub fn stop_flag() -> Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        let _ = ctrlc::set_handler(move || {
            if f.swap(true, Ordering::SeqCst) {
                say_err!("saferl: second interrupt, exiting now");
                std::process::exit(130);
            }
            say_err!("saferl: stopping (finishing the checkpoint and the recording)...");
        });
        flag
    })
    .clone()
}

/// Metadata written into recordings.
pub fn recording_metadata(config: &Config) -> std::collections::BTreeMap<String, String> {
    std::collections::BTreeMap::from([
        ("run".to_string(), config.run.name.clone()),
        ("seed".to_string(), config.run.seed.to_string()),
        ("env".to_string(), config.env.name.clone()),
        (
            "saferl_version".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        ("config".to_string(), config.to_toml()),
    ])
}

pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir)?;
        }
    }
    std::fs::write(path, serde_json::to_vec_pretty(value)?)
        .map_err(|e| anyhow!("write {}: {e}", path.display()))
}

/// The checkpoint a run goes on from (`--resume`): its folder and metadata.
pub struct ResumeFrom {
    pub dir: PathBuf,
    pub meta: saferl_core::checkpoint::CheckpointMeta,
}

impl ResumeFrom {
    /// Where the learner had consumed this actor's data.
    pub fn actor(&self, id: u32) -> Option<saferl_core::checkpoint::ActorPoint> {
        self.meta.resume.as_ref()?.actors.get(&id).copied()
    }
}

/// Config keys a resumed run may change: its budget and how it is watched.
const RESUMABLE_CHANGES: &[&str] = &[
    "run.env_steps",
    "run.out_dir",
    // Where the reward trains changes nothing it learns.
    "run.reward_learner",
    "actor.wait_timeout_s",
    "run.learner_gone_s",
    "checkpoint.",
    "eval.",
    "record.",
];

/// The checkpoint of `--resume`, checked against the config.
pub fn resume_from(
    exp: &ExperimentArgs,
    config: &Config,
) -> Result<Option<std::sync::Arc<ResumeFrom>>> {
    let Some(path) = &exp.resume else {
        return Ok(None);
    };
    let (dir, meta) = saferl_core::checkpoint::newest_checkpoint(path)
        .map_err(|e| anyhow!("--resume {}: {e}", path.display()))?;
    if meta.resume.is_none() {
        bail!(
            "--resume {}: the checkpoint holds no resume point (written by an older saferl)",
            dir.display()
        );
    }
    let flat = |toml_text: &str| -> Result<BTreeMap<String, String>> {
        let table: toml::Table = toml::from_str(toml_text)?;
        let mut out = BTreeMap::new();
        flatten("", &toml::Value::Table(table), &mut out);
        Ok(out)
    };
    let (now, then) = (flat(&config.to_toml())?, flat(&meta.config)?);
    let keys: std::collections::BTreeSet<&String> = now.keys().chain(then.keys()).collect();
    let differ: Vec<String> = keys
        .into_iter()
        .filter(|k| now.get(*k) != then.get(*k))
        .filter(|k| !RESUMABLE_CHANGES.iter().any(|p| k.starts_with(p)))
        .map(|k| {
            let show = |m: &BTreeMap<String, String>| m.get(k).cloned().unwrap_or("unset".into());
            format!(
                "{k} ({} in the checkpoint, {} now)",
                show(&then),
                show(&now)
            )
        })
        .collect();
    if !differ.is_empty() {
        bail!(
            "--resume {}: the config differs from the checkpoint's in {}; a resumed run may change only {}",
            dir.display(),
            differ.join(", "),
            RESUMABLE_CHANGES.join(", ")
        );
    }
    Ok(Some(std::sync::Arc::new(ResumeFrom { dir, meta })))
}

fn flatten(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn stamp_has_the_right_shape() {
        let s = super::utc_stamp();
        assert_eq!(s.len(), 15);
        assert!(s.starts_with("20"));
    }
}
