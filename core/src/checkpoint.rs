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
    /// Write into `dir` (created if needed). The JSON is written last, via
    /// a temporary file and a rename, so a crash mid-write never leaves a
    /// checkpoint whose JSON points at a half-written model.
    pub fn save(&self, dir: &Path) -> Result<PathBuf> {
        std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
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
        let model_tmp = dir.join(format!("{MODEL_FILE}.tmp"));
        safetensors::serialize_to_file(views, Some(info), &model_tmp)
            .map_err(|e| anyhow!("write {}: {e}", model_tmp.display()))?;
        std::fs::rename(&model_tmp, dir.join(MODEL_FILE))?;
        let meta_tmp = dir.join(format!("{META_FILE}.tmp"));
        std::fs::write(&meta_tmp, serde_json::to_vec_pretty(&self.meta)?)?;
        std::fs::rename(&meta_tmp, dir.join(META_FILE))?;
        Ok(dir.to_path_buf())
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
        let mut extra = BTreeMap::new();
        for (name, view) in st.tensors() {
            let is_layer = meta.nets.keys().any(|n| name.starts_with(&format!("{n}.")));
            if !is_layer && view.shape().len() == 1 && view.dtype() == Dtype::F32 {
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
        let ck = Checkpoint {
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
            },
            nets: BTreeMap::from([("actor".to_string(), net.clone())]),
            extra: BTreeMap::from([("log_alpha".to_string(), vec![-0.5])]),
        };
        let dir = std::env::temp_dir().join(format!("saferl-ck-{}", std::process::id()));
        ck.save(&dir).unwrap();
        let back = Checkpoint::load(&dir).unwrap();
        assert_eq!(back.meta, ck.meta);
        assert_eq!(back.policy().params(), net.params());
        assert_eq!(back.extra["log_alpha"], vec![-0.5]);
        // The weight tensor is [out, in]: PyTorch's nn.Linear layout.
        let bytes = std::fs::read(dir.join(MODEL_FILE)).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.tensor("actor.0.weight").unwrap().shape(), &[8, 3]);
        std::fs::remove_dir_all(dir).ok();
    }
}
