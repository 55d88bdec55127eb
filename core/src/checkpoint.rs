//! Checkpoints: networks as safetensors (PyTorch's `nn.Linear` layout, so
//! `torch`/`safetensors.torch.load_file` reads them) plus a small JSON of
//! config and counters.
//!
//! A checkpoint is a folder: `model.safetensors` and `checkpoint.json`.
//! Tensor names are `<net>.<layer>.weight` (`[out, in]`) and
//! `<net>.<layer>.bias` (`[out]`); extra state (optimiser moments, the SAC
//! temperature) is stored as `<name>` 1-D tensors, saved so that a later
//! resume can restore it; resuming a run is not built yet.
//! Counters in it (Adam's `*.adam.t`, TD3's `updates`) are `[4]` tensors of
//! 16-bit limbs (`nn::counter_to_f32s`), exact where one f32 would round.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::nn::{Mlp, MlpSpec};
use saferl_wire::{EnvSpec, PolicyHead};

pub const MODEL_FILE: &str = "model.safetensors";
pub const META_FILE: &str = "checkpoint.json";

/// `checkpoint.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub saferl_version: String,
    pub algo: String,
    pub env: EnvSpec,
    /// Every network in the file and its shape.
    pub nets: BTreeMap<String, MlpSpec>,
    /// The network that acts, and how its output becomes an action.
    pub policy_net: String,
    pub policy_head: PolicyHead,
    pub env_steps: u64,
    pub updates: u64,
    pub weights_version: u64,
    /// The run's config, as TOML.
    pub config: String,
    /// SHA3-256 of `model.safetensors`, hex (absent in old checkpoints).
    #[serde(default)]
    pub model_sha3_256: Option<String>,
    /// Where the run stood, for `--resume` (absent in old checkpoints).
    #[serde(default)]
    pub resume: Option<ResumePoint>,
}

/// Where a run stood when a checkpoint was taken, beside the tensors.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ResumePoint {
    /// Per actor: how far the learner had consumed its data.
    pub actors: BTreeMap<u32, ActorPoint>,
    /// The order the learner consumed batches in, as runs of one actor's
    /// batches: (actor, that actor's env steps at the run's last batch).
    pub order: Vec<(u32, u64)>,
    /// The file in the checkpoint folder holding the learner's data
    /// (`checkpoint.store_buffer`); else the run's recording refills it.
    pub data_file: Option<String>,
    /// Updates so far that only lowered the cost (a safe agent's recovery
    /// steps, the thesis's "backtracks"); absent in old checkpoints.
    #[serde(default)]
    pub recovery_updates: u64,
}

/// How far the learner had consumed one actor's data.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActorPoint {
    /// The actor's env steps at its last consumed batch.
    pub env_steps: u64,
    /// That batch's sequence number plus one: the actor's next batch.
    pub next_seq: u64,
    /// Episodes that ended in the consumed data.
    pub episodes: u64,
    /// The next episode id: a resumed actor starts its copies' episodes there.
    pub next_episode: u64,
    /// Whether the last consumed step left an episode open (a resume from
    /// here cuts it short).
    #[serde(default)]
    pub open: bool,
}

impl ResumePoint {
    /// Record one consumed batch.
    pub fn consumed(&mut self, b: &saferl_wire::TransitionBatch) {
        let p = self.actors.entry(b.actor).or_default();
        p.env_steps = p.env_steps.max(b.env_steps);
        p.next_seq = p.next_seq.max(b.seq + 1);
        for i in 0..b.len() {
            p.next_episode = p.next_episode.max(b.episode[i] + 1);
            p.episodes += (b.terminated[i] || b.truncated[i]) as u64;
        }
        if let Some(last) = b.len().checked_sub(1) {
            p.open = !(b.terminated[last] || b.truncated[last]);
        }
        match self.order.last_mut() {
            Some((a, upto)) if *a == b.actor => *upto = b.env_steps,
            _ => self.order.push((b.actor, b.env_steps)),
        }
    }

    /// Whether every actor's last consumed step ended an episode.
    pub fn at_episode_end(&self) -> bool {
        self.actors.values().all(|p| !p.open)
    }

    pub fn env_steps(&self) -> u64 {
        self.actors.values().map(|p| p.env_steps).sum()
    }

    /// Put `batches` (every actor's, in any order across actors, each
    /// actor's in its own order) into the order the learner consumed them,
    /// up to this point; an error names an actor whose data falls short.
    pub fn replay_order(
        &self,
        batches: Vec<saferl_wire::TransitionBatch>,
    ) -> Result<Vec<saferl_wire::TransitionBatch>> {
        let mut per_actor: BTreeMap<u32, std::collections::VecDeque<_>> = BTreeMap::new();
        for b in batches {
            if self
                .actors
                .get(&b.actor)
                .is_some_and(|p| b.env_steps <= p.env_steps)
            {
                per_actor.entry(b.actor).or_default().push_back(b);
            }
        }
        for q in per_actor.values_mut() {
            q.make_contiguous().sort_by_key(|b| b.seq);
        }
        let mut out = Vec::new();
        for &(actor, upto) in &self.order {
            let q = per_actor.entry(actor).or_default();
            let mut reached = 0;
            while q.front().is_some_and(|b| b.env_steps <= upto) {
                let b = q.pop_front().expect("front exists");
                reached = b.env_steps;
                out.push(b);
            }
            if reached != upto {
                bail!(
                    "the data holds actor {actor}'s transitions up to env step {reached}, \
                     the learner had consumed them up to {upto}"
                );
            }
        }
        Ok(out)
    }
}

/// A checkpoint in memory: networks and named extra vectors.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    pub meta: CheckpointMeta,
    pub nets: BTreeMap<String, Mlp>,
    pub extra: BTreeMap<String, Vec<f32>>,
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn from_le(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

impl Checkpoint {
    /// Write into `dir` atomically: into a temporary sibling, every file
    /// fsynced, then renamed into place (an older `dir` is replaced).
    /// `files` are written beside the model (e.g. the learner's data).
    pub fn save(&mut self, dir: &Path, files: &[(&str, &[u8])]) -> Result<PathBuf> {
        let parent = dir
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).with_context(|| format!("create {}", parent.display()))?;
        let name = dir
            .file_name()
            .ok_or_else(|| anyhow!("checkpoint folder {} has no name", dir.display()))?
            .to_string_lossy()
            .into_owned();
        let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)?;
        }
        std::fs::create_dir(&tmp).with_context(|| format!("create {}", tmp.display()))?;
        let model = self.model_bytes()?;
        self.meta.model_sha3_256 = Some(sha3_hex(&model));
        let written = (|| -> Result<()> {
            write_synced(&tmp.join(MODEL_FILE), &model)?;
            for (file, bytes) in files {
                write_synced(&tmp.join(file), bytes)?;
            }
            write_synced(
                &tmp.join(META_FILE),
                &serde_json::to_vec_pretty(&self.meta)?,
            )?;
            sync_dir(&tmp)
        })();
        if let Err(e) = written {
            // What a full disk let through is no checkpoint: not left to fill it.
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        if dir.exists() {
            let old = parent.join(format!(".{name}.old-{}", std::process::id()));
            std::fs::rename(dir, &old)?;
            std::fs::rename(&tmp, dir)?;
            std::fs::remove_dir_all(&old)?;
        } else {
            std::fs::rename(&tmp, dir)?;
        }
        sync_dir(parent)?;
        Ok(dir.to_path_buf())
    }

    fn model_bytes(&self) -> Result<Vec<u8>> {
        let mut named: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (name, net) in &self.nets {
            let spec = net.spec();
            for l in 0..spec.layers() {
                let (w, b) = net.layer(l);
                let (i, o) = (spec.sizes[l], spec.sizes[l + 1]);
                named.push((format!("{name}.{l}.weight"), vec![o, i], le_bytes(w)));
                named.push((format!("{name}.{l}.bias"), vec![o], le_bytes(b)));
            }
        }
        for (name, v) in &self.extra {
            named.push((name.clone(), vec![v.len()], le_bytes(v)));
        }
        let views: Vec<(String, TensorView)> = named
            .iter()
            .map(|(n, shape, bytes)| {
                TensorView::new(Dtype::F32, shape.clone(), bytes)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| anyhow!("tensor {n}: {e}"))
            })
            .collect::<Result<_>>()?;
        let info = HashMap::from([("format".to_string(), "pt".to_string())]);
        safetensors::serialize(views, Some(info)).map_err(|e| anyhow!("serialise model: {e}"))
    }

    /// Read a checkpoint folder (or the `checkpoint.json` / `model.safetensors` in it).
    pub fn load(path: &Path) -> Result<Self> {
        let dir = if path.is_dir() {
            path.to_path_buf()
        } else {
            path.parent().map(Path::to_path_buf).unwrap_or_default()
        };
        let meta_path = dir.join(META_FILE);
        let meta: CheckpointMeta = serde_json::from_slice(
            &std::fs::read(&meta_path).with_context(|| format!("read {}", meta_path.display()))?,
        )
        .with_context(|| format!("parse {}", meta_path.display()))?;
        let model_path = dir.join(MODEL_FILE);
        let bytes =
            std::fs::read(&model_path).with_context(|| format!("read {}", model_path.display()))?;
        if let Some(want) = &meta.model_sha3_256 {
            let got = sha3_hex(&bytes);
            if &got != want {
                bail!(
                    "{}: SHA3-256 {got} is not the {want} its checkpoint.json names (a damaged or replaced file)",
                    model_path.display()
                );
            }
        }
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| anyhow!("{}: {e}", model_path.display()))?;
        let get = |name: &str, want: &[usize]| -> Result<Vec<f32>> {
            let t = st.tensor(name).map_err(|e| anyhow!("tensor {name}: {e}"))?;
            if t.dtype() != Dtype::F32 || t.shape() != want {
                bail!(
                    "tensor {name}: {:?} {:?}, expected F32 {:?}",
                    t.dtype(),
                    t.shape(),
                    want
                );
            }
            Ok(from_le(t.data()))
        };
        let mut nets = BTreeMap::new();
        for (name, spec) in &meta.nets {
            let mut params = Vec::with_capacity(spec.num_params());
            for l in 0..spec.layers() {
                let (i, o) = (spec.sizes[l], spec.sizes[l + 1]);
                params.extend(get(&format!("{name}.{l}.weight"), &[o, i])?);
                params.extend(get(&format!("{name}.{l}.bias"), &[o])?);
            }
            let net = Mlp::from_params(spec.clone(), params).map_err(|e| anyhow!("{name}: {e}"))?;
            if net.params().iter().any(|p| !p.is_finite()) {
                bail!(
                    "network {name} in {} holds non-finite parameters",
                    model_path.display()
                );
            }
            nets.insert(name.clone(), net);
        }
        let layers: std::collections::HashSet<String> = meta
            .nets
            .iter()
            .flat_map(|(n, spec)| {
                (0..spec.layers())
                    .flat_map(move |l| [format!("{n}.{l}.weight"), format!("{n}.{l}.bias")])
            })
            .collect();
        let mut extra = BTreeMap::new();
        for (name, view) in st.tensors() {
            if !layers.contains(&name) && view.shape().len() == 1 && view.dtype() == Dtype::F32 {
                extra.insert(name, from_le(view.data()));
            }
        }
        if !nets.contains_key(&meta.policy_net) {
            bail!(
                "checkpoint names policy network {:?} but does not hold it",
                meta.policy_net
            );
        }
        Ok(Checkpoint { meta, nets, extra })
    }

    pub fn policy(&self) -> &Mlp {
        &self.nets[&self.meta.policy_net]
    }
}

fn sha3_hex(bytes: &[u8]) -> String {
    use sha3::{Digest, Sha3_256};
    Sha3_256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let mut f =
        std::fs::File::create(path).with_context(|| format!("create {}", path.display()))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .with_context(|| format!("write {}", path.display()))
}

fn sync_dir(dir: &Path) -> Result<()> {
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .with_context(|| format!("sync {}", dir.display()))
}

/// The checkpoint folders under a run's `checkpoints/` (or the folder
/// itself if it is one), newest first: by env steps, then updates.
pub fn checkpoints_of(path: &Path) -> Result<Vec<(PathBuf, CheckpointMeta)>> {
    let read_meta = |dir: &Path| -> Option<CheckpointMeta> {
        let bytes = std::fs::read(dir.join(META_FILE)).ok()?;
        serde_json::from_slice(&bytes).ok()
    };
    if let Some(meta) = read_meta(path) {
        return Ok(vec![(path.to_path_buf(), meta)]);
    }
    let root = path.join("checkpoints");
    let entries = std::fs::read_dir(&root).with_context(|| {
        format!(
            "{} is neither a checkpoint folder nor a run folder with checkpoints/",
            path.display()
        )
    })?;
    let mut found: Vec<(PathBuf, CheckpointMeta)> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            !p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .filter_map(|p| read_meta(&p).map(|m| (p, m)))
        .collect();
    found.sort_by_key(|(_, m)| std::cmp::Reverse((m.env_steps, m.updates)));
    Ok(found)
}

/// The newest checkpoint of a run folder, or the checkpoint folder itself.
pub fn newest_checkpoint(path: &Path) -> Result<(PathBuf, CheckpointMeta)> {
    checkpoints_of(path)?
        .into_iter()
        .next()
        .ok_or_else(|| anyhow!("no checkpoint under {}", path.display()))
}

/// Keep the newest `keep` periodic checkpoints (folders named
/// `<prefix><n>`) under `root`; 0 keeps all.
pub fn rotate(root: &Path, prefix: &str, keep: usize) -> Result<()> {
    if keep == 0 {
        return Ok(());
    }
    let mut numbered: Vec<(u64, PathBuf)> = std::fs::read_dir(root)?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let n = name.strip_prefix(prefix)?.parse().ok()?;
            Some((n, e.path()))
        })
        .collect();
    numbered.sort();
    let drop = numbered.len().saturating_sub(keep);
    for (_, dir) in numbered.into_iter().take(drop) {
        std::fs::remove_dir_all(&dir).with_context(|| format!("remove {}", dir.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Activation;
    use crate::rng::Rng;

    #[test]
    fn round_trips_networks_and_extras() {
        let mut rng = Rng::new(4);
        let spec = MlpSpec::new(vec![3, 8, 2], Activation::Relu, Activation::Identity);
        let net = Mlp::new(spec.clone(), &mut rng);
        let mut ck = Checkpoint {
            meta: CheckpointMeta {
                saferl_version: "test".into(),
                algo: "sac".into(),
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
                nets: BTreeMap::from([("actor".to_string(), spec)]),
                policy_net: "actor".into(),
                policy_head: PolicyHead::SquashedGaussian {
                    log_std_min: -20.0,
                    log_std_max: 2.0,
                },
                env_steps: 10,
                updates: 5,
                weights_version: 2,
                config: String::new(),
                model_sha3_256: None,
                resume: None,
            },
            nets: BTreeMap::from([("actor".to_string(), net.clone())]),
            extra: BTreeMap::from([
                ("log_alpha".to_string(), vec![-0.5]),
                ("actor.adam.m".to_string(), vec![0.5; 3]),
            ]),
        };
        let dir = std::env::temp_dir().join(format!("saferl-ck-{}", std::process::id()));
        ck.save(&dir, &[]).unwrap();
        let back = Checkpoint::load(&dir).unwrap();
        assert_eq!(back.meta, ck.meta);
        assert!(ck.meta.model_sha3_256.is_some());
        assert_eq!(back.policy().params(), net.params());
        assert_eq!(back.extra["log_alpha"], vec![-0.5]);
        assert_eq!(
            back.extra["actor.adam.m"],
            vec![0.5; 3],
            "a network's optimiser state is kept"
        );
        // The weight tensor is [out, in]: PyTorch's nn.Linear layout.
        let bytes = std::fs::read(dir.join(MODEL_FILE)).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.tensor("actor.0.weight").unwrap().shape(), &[8, 3]);
        // Saving again replaces the folder whole; a damaged model is refused.
        ck.extra.insert("log_alpha".into(), vec![0.25]);
        ck.save(&dir, &[("data.bin", b"abc")]).unwrap();
        assert_eq!(
            Checkpoint::load(&dir).unwrap().extra["log_alpha"],
            vec![0.25]
        );
        assert_eq!(std::fs::read(dir.join("data.bin")).unwrap(), b"abc");
        let mut model = std::fs::read(dir.join(MODEL_FILE)).unwrap();
        let last = model.len() - 1;
        model[last] ^= 1;
        std::fs::write(dir.join(MODEL_FILE), model).unwrap();
        let err = Checkpoint::load(&dir).unwrap_err().to_string();
        assert!(err.contains("SHA3-256"), "{err}");
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn rotation_keeps_the_newest_and_replay_order_follows_the_learner() {
        let root = std::env::temp_dir().join(format!("saferl-rot-{}", std::process::id()));
        for n in [10, 30, 20, 40] {
            std::fs::create_dir_all(root.join(format!("update-{n}"))).unwrap();
        }
        std::fs::create_dir_all(root.join("final")).unwrap();
        rotate(&root, "update-", 2).unwrap();
        let mut left: Vec<String> = std::fs::read_dir(&root)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, ["final", "update-30", "update-40"]);
        std::fs::remove_dir_all(root).ok();

        // Two actors, consumed 0,0,1,0,1 (batches of 5 steps); then more data.
        let batch = |actor, seq: u64| {
            let mut b = saferl_wire::TransitionBatch::new(actor, 1, 1);
            b.seq = seq;
            b.env_steps = 5 * (seq + 1);
            b
        };
        let mut point = ResumePoint::default();
        for (a, s) in [(0, 0), (0, 1), (1, 0), (0, 2), (1, 1)] {
            point.consumed(&batch(a, s));
        }
        assert_eq!(point.order, [(0, 10), (1, 5), (0, 15), (1, 10)]);
        let recorded = vec![
            batch(1, 0),
            batch(1, 1),
            batch(1, 2),
            batch(0, 0),
            batch(0, 1),
            batch(0, 2),
            batch(0, 3),
        ];
        let order: Vec<(u32, u64)> = point
            .replay_order(recorded)
            .unwrap()
            .iter()
            .map(|b| (b.actor, b.seq))
            .collect();
        assert_eq!(order, [(0, 0), (0, 1), (1, 0), (0, 2), (1, 1)]);
        let short = vec![batch(0, 0), batch(1, 0)];
        let err = point.replay_order(short).unwrap_err().to_string();
        assert!(err.contains("actor 0"), "{err}");
    }
}
