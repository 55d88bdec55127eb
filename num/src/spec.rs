//! What an environment looks like from outside: the one type that the
//! environments, the networks and the wire all speak.

use serde::{Deserialize, Serialize};

/// The largest dimension any received message may claim.
pub const MAX_DIM: usize = 1 << 20;

/// Why a spec is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpecError {
    #[error("bad dimensions: {0}")]
    Dimensions(String),
    #[error("non-finite value in `{0}`")]
    NonFinite(&'static str),
}

/// What an environment looks like from outside.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    pub name: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Observation bounds; may be infinite (written `"inf"`/`"-inf"` in JSON).
    #[serde(with = "bounds")]
    pub obs_low: Vec<f32>,
    #[serde(with = "bounds")]
    pub obs_high: Vec<f32>,
    pub act_low: Vec<f32>,
    pub act_high: Vec<f32>,
    /// Episode step limit (truncation).
    pub horizon: usize,
    pub has_cost: bool,
}

/// Bounds that may be infinite: plain floats in binary formats; in
/// human-readable ones (JSON has no infinity) infinities become strings.
mod bounds {
    use serde::{de, Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    #[serde(untagged)]
    enum Readable {
        Number(f32),
        Text(String),
    }

    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        if !s.is_human_readable() {
            return v.serialize(s);
        }
        let r: Vec<Readable> = v
            .iter()
            .map(|&x| match x {
                x if x == f32::INFINITY => Readable::Text("inf".into()),
                x if x == f32::NEG_INFINITY => Readable::Text("-inf".into()),
                x => Readable::Number(x),
            })
            .collect();
        r.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        if !d.is_human_readable() {
            return Vec::<f32>::deserialize(d);
        }
        Vec::<Readable>::deserialize(d)?
            .into_iter()
            .map(|r| match r {
                Readable::Number(x) => Ok(x),
                Readable::Text(t) if t == "inf" => Ok(f32::INFINITY),
                Readable::Text(t) if t == "-inf" => Ok(f32::NEG_INFINITY),
                Readable::Text(t) => Err(de::Error::custom(format!(
                    "bound {t:?}: a number, \"inf\" or \"-inf\""
                ))),
            })
            .collect()
    }
}

impl EnvSpec {
    /// The checks every received environment spec passes.
    pub fn validate(&self) -> Result<(), SpecError> {
        dim("obs_dim", self.obs_dim)?;
        dim("act_dim", self.act_dim)?;
        dim("horizon", self.horizon)?;
        len("obs_low", self.obs_low.len(), self.obs_dim)?;
        len("obs_high", self.obs_high.len(), self.obs_dim)?;
        len("act_low", self.act_low.len(), self.act_dim)?;
        len("act_high", self.act_high.len(), self.act_dim)?;
        if self
            .obs_low
            .iter()
            .chain(&self.obs_high)
            .any(|x| x.is_nan())
        {
            return Err(SpecError::NonFinite("obs bounds"));
        }
        finite("act_low", &self.act_low)?;
        finite("act_high", &self.act_high)?;
        if self.act_low.iter().zip(&self.act_high).any(|(l, h)| l >= h) {
            return Err(SpecError::Dimensions(
                "act_low must be below act_high".into(),
            ));
        }
        Ok(())
    }
}

/// Every value finite.
pub fn finite(name: &'static str, xs: &[f32]) -> Result<(), SpecError> {
    if xs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(SpecError::NonFinite(name))
    }
}

/// A dimension in 1..=MAX_DIM.
pub fn dim(name: &str, value: usize) -> Result<usize, SpecError> {
    if value == 0 || value > MAX_DIM {
        Err(SpecError::Dimensions(format!(
            "{name} = {value}, must be in 1..={MAX_DIM}"
        )))
    } else {
        Ok(value)
    }
}

/// A length that must equal another.
pub fn len(name: &str, got: usize, want: usize) -> Result<(), SpecError> {
    if got == want {
        Ok(())
    } else {
        Err(SpecError::Dimensions(format!(
            "{name} has {got} values, expected {want}"
        )))
    }
}
