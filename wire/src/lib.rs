//! saferl-wire: messages that cross the wire, in a versioned envelope, the
//! one codec ([`codec`]) and the run's key space ([`keys`]).
//!
//! A payload is `header (schema version, kind)` followed by the body, both
//! encoded by [`crate::codec`]. [`decode`] is the only way in: it checks the
//! version and kind, decodes, rejects trailing bytes, and validates shapes and
//! finiteness, so a message that returns `Ok` is safe to store.

use serde::{de::DeserializeOwned, Deserialize, Serialize};
use thiserror::Error;

pub mod codec;
pub mod keys;
pub mod stream;
pub use saferl_num::nn::ensemble::{MemberWeights, ModelWeights};
use saferl_num::nn::MlpSpec;

/// Bumped whenever a message's layout changes (2: `Weights` lost the
/// observation normaliser no producer ever set; 3: transitions carry the
/// behaviour policy's log-density, `Control::Collect`; 4: stops and
/// acknowledgements name the learner's incarnation; 5: so do weights and
/// model weights, and plans their planner).
pub const SCHEMA_VERSION: u16 = 5;
/// The oldest schema this build still reads (recordings made before the
/// last bump stay readable): a message kind whose layout has not changed
/// since decodes as it is, one that has by its [`Message::decode_older`].
pub const OLDEST_READABLE: u16 = 3;

/// Largest dimension or count any message may declare (hostile-size guard).
pub use saferl_num::spec::{EnvSpec, SpecError, MAX_DIM};
// The dimension checks every message shares (their errors convert to WireError).
use saferl_num::spec::{dim, finite, len};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum Kind {
    Spec = 1,
    Transitions = 2,
    Episode = 3,
    Weights = 4,
    Metrics = 5,
    Control = 6,
    PlanRequest = 7,
    PlanReply = 8,
    Model = 9,
    EvalRequest = 10,
    Evaluation = 11,
    State = 12,
}

impl Kind {
    pub const ALL: [Kind; 12] = [
        Kind::Spec,
        Kind::Transitions,
        Kind::Episode,
        Kind::Weights,
        Kind::Metrics,
        Kind::Control,
        Kind::PlanRequest,
        Kind::PlanReply,
        Kind::Model,
        Kind::EvalRequest,
        Kind::Evaluation,
        Kind::State,
    ];
    /// The schema name written to MCAP.
    pub fn type_name(self) -> &'static str {
        match self {
            Kind::Spec => "saferl.ActorSpec",
            Kind::Transitions => "saferl.TransitionBatch",
            Kind::Episode => "saferl.EpisodeSummary",
            Kind::Weights => "saferl.Weights",
            Kind::Metrics => "saferl.Metrics",
            Kind::Control => "saferl.Control",
            Kind::PlanRequest => "saferl.PlanRequest",
            Kind::PlanReply => "saferl.PlanReply",
            Kind::Model => "saferl.ModelWeights",
            Kind::EvalRequest => "saferl.EvalRequest",
            Kind::Evaluation => "saferl.Evaluation",
            Kind::State => "saferl.ModelState",
        }
    }
}

#[derive(Debug, Error, Clone, PartialEq)]
pub enum WireError {
    #[error("does not decode: {0}")]
    Malformed(String),
    #[error("schema version {got}, this build speaks {want}")]
    Schema { got: u16, want: u16 },
    #[error("expected a {want:?} message, got {got:?}")]
    WrongKind { got: Kind, want: Kind },
    #[error("bad dimensions: {0}")]
    Dimensions(String),
    #[error("non-finite value in `{0}`")]
    NonFinite(&'static str),
    /// Well formed, but not from whom it must come (a stop from no learner
    /// of this run, an acknowledgement of steps never sent).
    #[error("unauthorised: {0}")]
    Unauthorised(String),
    /// More than a receiver holds: its queue full, its topics all taken.
    #[error("over a limit: {0}")]
    Overload(String),
    /// From a sender this receiver has not yet seen join, while it has seen
    /// none: a learner's first weights can overtake its liveliness token.
    /// Held until one joins, not counted.
    #[error("before any sender joined: {0}")]
    Early(String),
}

impl From<SpecError> for WireError {
    fn from(e: SpecError) -> Self {
        match e {
            SpecError::Dimensions(d) => WireError::Dimensions(d),
            SpecError::NonFinite(what) => WireError::NonFinite(what),
        }
    }
}

impl WireError {
    /// A short stable label for counting rejections by cause.
    pub fn label(&self) -> &'static str {
        match self {
            WireError::Malformed(_) => "malformed",
            WireError::Schema { .. } => "schema",
            WireError::WrongKind { .. } => "kind",
            WireError::Dimensions(_) => "dimensions",
            WireError::NonFinite(_) => "non_finite",
            WireError::Unauthorised(_) => "unauthorised",
            WireError::Overload(_) => "overload",
            WireError::Early(_) => "early",
        }
    }
}

/// A message type: its kind tag and its own validity check.
pub trait Message: Serialize + DeserializeOwned {
    const KIND: Kind;
    /// Shapes consistent, sizes sane, floats finite.
    fn validate(&self) -> Result<(), WireError>;
    /// The body of a message written by schema `schema` (between
    /// [`OLDEST_READABLE`] and the current one): by default its layout is
    /// unchanged since.
    fn decode_older(_schema: u16, body: &[u8]) -> Result<Self, WireError> {
        codec::decode_exact(body).map_err(WireError::Malformed)
    }
}

#[derive(Serialize, Deserialize)]
struct Header {
    schema: u16,
    kind: Kind,
}

/// Encode `msg` in its envelope.
pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    let mut out = Vec::new();
    codec::encode_into(
        &Header {
            schema: SCHEMA_VERSION,
            kind: M::KIND,
        },
        &mut out,
    )
    .expect("encoding a header cannot fail");
    codec::encode_into(msg, &mut out).expect("encoding into a Vec cannot fail");
    out
}

/// Read the envelope header: the message kind and where the body starts.
pub fn peek_kind(bytes: &[u8]) -> Result<(Kind, usize), WireError> {
    peek_header(bytes).map(|(h, at)| (h.kind, at))
}

fn peek_header(bytes: &[u8]) -> Result<(Header, usize), WireError> {
    let (h, used): (Header, usize) = codec::decode_prefix(bytes).map_err(WireError::Malformed)?;
    if !(OLDEST_READABLE..=SCHEMA_VERSION).contains(&h.schema) {
        return Err(WireError::Schema {
            got: h.schema,
            want: SCHEMA_VERSION,
        });
    }
    Ok((h, used))
}

/// Decode and validate a message of type `M`.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, WireError> {
    let (h, at) = peek_header(bytes)?;
    if h.kind != M::KIND {
        return Err(WireError::WrongKind {
            got: h.kind,
            want: M::KIND,
        });
    }
    let msg: M = if h.schema == SCHEMA_VERSION {
        codec::decode_exact(&bytes[at..]).map_err(WireError::Malformed)?
    } else {
        M::decode_older(h.schema, &bytes[at..])?
    };
    msg.validate()?;
    Ok(msg)
}

/// Any message, for tools that read every channel (recorder, inspect, replay).
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", content = "body")]
pub enum AnyMessage {
    Spec(ActorSpec),
    Transitions(TransitionBatch),
    Episode(EpisodeSummary),
    Weights(Weights),
    Metrics(Metrics),
    Control(Control),
    PlanRequest(PlanRequest),
    PlanReply(PlanReply),
    Model(ModelWeights),
    EvalRequest(EvalRequest),
    Evaluation(Evaluation),
    State(ModelState),
}

pub fn decode_any(bytes: &[u8]) -> Result<AnyMessage, WireError> {
    let (kind, _) = peek_kind(bytes)?;
    Ok(match kind {
        Kind::Spec => AnyMessage::Spec(decode(bytes)?),
        Kind::Transitions => AnyMessage::Transitions(decode(bytes)?),
        Kind::Episode => AnyMessage::Episode(decode(bytes)?),
        Kind::Weights => AnyMessage::Weights(decode(bytes)?),
        Kind::Metrics => AnyMessage::Metrics(decode(bytes)?),
        Kind::Control => AnyMessage::Control(decode(bytes)?),
        Kind::PlanRequest => AnyMessage::PlanRequest(decode(bytes)?),
        Kind::PlanReply => AnyMessage::PlanReply(decode(bytes)?),
        Kind::Model => AnyMessage::Model(decode(bytes)?),
        Kind::EvalRequest => AnyMessage::EvalRequest(decode(bytes)?),
        Kind::Evaluation => AnyMessage::Evaluation(decode(bytes)?),
        Kind::State => AnyMessage::State(decode(bytes)?),
    })
}

/// Published by an actor when it starts (and on request): who it is and what it steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActorSpec {
    pub actor: u32,
    pub num_envs: u32,
    pub seed: u64,
    pub env: EnvSpec,
}

impl Message for ActorSpec {
    const KIND: Kind = Kind::Spec;
    fn validate(&self) -> Result<(), WireError> {
        dim("num_envs", self.num_envs as usize)?;
        Ok(self.env.validate()?)
    }
}

/// A batch of transitions as a struct of arrays; row i of each array is transition i.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    pub actor: u32,
    /// Batch sequence number per actor, from 0.
    pub seq: u64,
    /// The actor's env steps after this batch (all its envs together).
    pub env_steps: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub cost: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// The MDP ended (no bootstrap).
    pub terminated: Vec<bool>,
    /// Cut by a time limit (bootstrap from next_obs).
    pub truncated: Vec<bool>,
    pub episode: Vec<u64>,
    pub policy_version: Vec<u64>,
    /// log pi_b(a|s): the density of each action under the distribution the
    /// actor drew it from (what on-policy estimators need). Empty unless
    /// every action of the batch was drawn from a density the actor knows
    /// exactly: a squashed-Gaussian policy, or the uniform warm-up.
    pub behaviour_logp: Vec<f32>,
}

impl TransitionBatch {
    pub fn new(actor: u32, obs_dim: usize, act_dim: usize) -> Self {
        TransitionBatch {
            actor,
            obs_dim,
            act_dim,
            ..Default::default()
        }
    }
    pub fn len(&self) -> usize {
        self.reward.len()
    }
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        cost: f32,
        next_obs: &[f32],
        terminated: bool,
        truncated: bool,
        episode: u64,
        policy_version: u64,
    ) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        debug_assert_eq!(action.len(), self.act_dim);
        self.obs.extend_from_slice(obs);
        self.action.extend_from_slice(action);
        self.reward.push(reward);
        self.cost.push(cost);
        self.next_obs.extend_from_slice(next_obs);
        self.terminated.push(terminated);
        self.truncated.push(truncated);
        self.episode.push(episode);
        self.policy_version.push(policy_version);
    }
    /// Append transition `i` of `src` (same dimensions), its behaviour
    /// log-density included when `src` has them.
    pub fn push_from(&mut self, src: &TransitionBatch, i: usize) {
        let (od, ad) = (src.obs_dim, src.act_dim);
        self.push(
            &src.obs[i * od..(i + 1) * od],
            &src.action[i * ad..(i + 1) * ad],
            src.reward[i],
            src.cost[i],
            &src.next_obs[i * od..(i + 1) * od],
            src.terminated[i],
            src.truncated[i],
            src.episode[i],
            src.policy_version[i],
        );
        if let Some(&l) = src.behaviour_logp.get(i) {
            self.behaviour_logp.push(l);
        }
    }
    pub fn clear(&mut self) {
        self.obs.clear();
        self.action.clear();
        self.reward.clear();
        self.cost.clear();
        self.next_obs.clear();
        self.terminated.clear();
        self.truncated.clear();
        self.episode.clear();
        self.policy_version.clear();
        self.behaviour_logp.clear();
    }
    /// Check against the dimensions a receiver expects.
    pub fn check_dims(&self, obs_dim: usize, act_dim: usize) -> Result<(), WireError> {
        if self.obs_dim != obs_dim || self.act_dim != act_dim {
            return Err(WireError::Dimensions(format!(
                "batch has obs_dim {} act_dim {}, run has {obs_dim} and {act_dim}",
                self.obs_dim, self.act_dim
            )));
        }
        Ok(())
    }
}

impl Message for TransitionBatch {
    const KIND: Kind = Kind::Transitions;
    fn validate(&self) -> Result<(), WireError> {
        let n = self.reward.len();
        dim("obs_dim", self.obs_dim)?;
        dim("act_dim", self.act_dim)?;
        if n > MAX_DIM {
            return Err(WireError::Dimensions(format!("{n} transitions")));
        }
        len("obs", self.obs.len(), n * self.obs_dim)?;
        len("next_obs", self.next_obs.len(), n * self.obs_dim)?;
        len("action", self.action.len(), n * self.act_dim)?;
        len("cost", self.cost.len(), n)?;
        len("terminated", self.terminated.len(), n)?;
        len("truncated", self.truncated.len(), n)?;
        len("episode", self.episode.len(), n)?;
        len("policy_version", self.policy_version.len(), n)?;
        if !self.behaviour_logp.is_empty() {
            len("behaviour_logp", self.behaviour_logp.len(), n)?;
        }
        finite("behaviour_logp", &self.behaviour_logp)?;
        finite("obs", &self.obs)?;
        finite("next_obs", &self.next_obs)?;
        finite("action", &self.action)?;
        finite("reward", &self.reward)?;
        Ok(finite("cost", &self.cost)?)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub actor: u32,
    pub episode: u64,
    pub env_index: u32,
    pub ret: f64,
    pub cost: f64,
    pub length: u64,
    /// The actor's env steps when the episode ended.
    pub env_steps: u64,
    pub policy_version: u64,
    /// True if the MDP terminated, false if it was truncated.
    pub terminated: bool,
}

impl Message for EpisodeSummary {
    const KIND: Kind = Kind::Episode;
    fn validate(&self) -> Result<(), WireError> {
        if !self.ret.is_finite() {
            return Err(WireError::NonFinite("ret"));
        }
        if !self.cost.is_finite() {
            return Err(WireError::NonFinite("cost"));
        }
        Ok(())
    }
}

/// The epsilon in log(1 - tanh(u)^2 + eps) (SB3's), wherever a squashed
/// Gaussian's density is taken.
pub const SQUASH_EPS: f64 = 1e-6;
/// log(2 pi) / 2.
pub const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;

/// How the actor turns a policy network's output into an action in [-1, 1]^A
/// (then scaled to the action bounds).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum PolicyHead {
    /// tanh(output); exploration adds Gaussian noise of this std (TD3, LBPO).
    Deterministic { noise_std: f32 },
    /// Output is [mean, log_std]; action = tanh(mean + std * eps) (SAC).
    SquashedGaussian { log_std_min: f32, log_std_max: f32 },
}

impl PolicyHead {
    /// Network outputs per action dimension: the action (1), or the mean
    /// and the raw log-std (2; outputs `0..A` then `A..2A`).
    pub fn outputs_per_action(self) -> usize {
        match self {
            PolicyHead::Deterministic { .. } => 1,
            PolicyHead::SquashedGaussian { .. } => 2,
        }
    }

    /// Whether exploring draws noise at all.
    pub fn explores(self) -> bool {
        match self {
            PolicyHead::Deterministic { noise_std } => noise_std > 0.0,
            PolicyHead::SquashedGaussian { .. } => true,
        }
    }

    /// One action component in [-1, 1] from the network's outputs for it:
    /// `out` (deterministic: the action, already squashed by the network's
    /// tanh; squashed Gaussian: the mean), `raw_log_std` (squashed Gaussian
    /// only) and `z`, a standard normal when exploring (`None`: the
    /// deterministic action). The actor, the evaluator and the planner all
    /// act through this; SAC's differentiable `squash_forward` is its twin.
    #[inline]
    pub fn act(self, out: f32, raw_log_std: f32, z: Option<f32>) -> f32 {
        match (self, z) {
            (PolicyHead::Deterministic { .. }, None) => out.clamp(-1.0, 1.0),
            (PolicyHead::Deterministic { noise_std }, Some(z)) => {
                (out + noise_std * z).clamp(-1.0, 1.0)
            }
            (PolicyHead::SquashedGaussian { .. }, None) => out.tanh(),
            (
                PolicyHead::SquashedGaussian {
                    log_std_min,
                    log_std_max,
                },
                Some(z),
            ) => (out + raw_log_std.clamp(log_std_min, log_std_max).exp() * z).tanh(),
        }
    }

    /// The log-density of one component `a` of an action that [`act`](Self::act)
    /// drew with the standard normal `z`: for the squashed Gaussian,
    /// log N(u; mean, std) - log(1 - tanh(u)^2), with SB3's epsilon inside the
    /// log; `None` for deterministic heads (their noise is clipped, so no
    /// exact density).
    #[inline]
    pub fn log_density(self, raw_log_std: f32, z: f32, a: f32) -> Option<f32> {
        match self {
            PolicyHead::Deterministic { .. } => None,
            PolicyHead::SquashedGaussian {
                log_std_min,
                log_std_max,
            } => {
                let ls = raw_log_std.clamp(log_std_min, log_std_max);
                Some(
                    -0.5 * z * z
                        - ls
                        - HALF_LOG_2PI as f32
                        - (1.0 - a * a + SQUASH_EPS as f32).ln(),
                )
            }
        }
    }
}

/// A network's parameters with a version that only increases.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    pub net: String,
    pub version: u64,
    /// The incarnation of the learner that made them (its liveliness
    /// token's id): roles install weights only from a learner of the run.
    pub learner: u32,
    pub spec: MlpSpec,
    pub params: Vec<f32>,
    pub head: Option<PolicyHead>,
    /// Env steps the learner had consumed when it produced these weights.
    pub trained_steps: u64,
    pub updates: u64,
}

impl Weights {
    /// Whether these are a policy for an environment of `obs_dim`
    /// observations and `act_dim` actions (its head decides the output width).
    pub fn check_policy(&self, obs_dim: usize, act_dim: usize) -> Result<(), WireError> {
        let (input, output) = (self.spec.input(), self.spec.output_dim());
        let want = match self.head {
            None => {
                return Err(WireError::Dimensions(format!(
                    "{:?} is no policy: no head",
                    self.net
                )))
            }
            Some(head) => head.outputs_per_action() * act_dim,
        };
        if input != obs_dim || output != want {
            return Err(WireError::Dimensions(format!(
                "policy maps {input} inputs to {output} outputs; the environment needs {obs_dim} to {want}"
            )));
        }
        Ok(())
    }
}

/// `Weights` as schemas 3 and 4 wrote them: no learner incarnation.
#[derive(Serialize, Deserialize)]
struct WeightsV4 {
    net: String,
    version: u64,
    spec: MlpSpec,
    params: Vec<f32>,
    head: Option<PolicyHead>,
    trained_steps: u64,
    updates: u64,
}

impl From<WeightsV4> for Weights {
    fn from(w: WeightsV4) -> Self {
        Weights {
            net: w.net,
            version: w.version,
            learner: UNKNOWN_LEARNER,
            spec: w.spec,
            params: w.params,
            head: w.head,
            trained_steps: w.trained_steps,
            updates: w.updates,
        }
    }
}

/// Decode a body of an older layout `Old` and convert it.
fn decode_as<Old: DeserializeOwned, M: From<Old>>(body: &[u8]) -> Result<M, WireError> {
    codec::decode_exact::<Old>(body)
        .map(M::from)
        .map_err(WireError::Malformed)
}

impl Message for Weights {
    const KIND: Kind = Kind::Weights;
    fn decode_older(_schema: u16, body: &[u8]) -> Result<Self, WireError> {
        decode_as::<WeightsV4, _>(body)
    }
    fn validate(&self) -> Result<(), WireError> {
        let s = &self.spec;
        if s.sizes.len() < 2 || s.sizes.len() > 64 {
            return Err(WireError::Dimensions(format!(
                "{} layer sizes",
                s.sizes.len()
            )));
        }
        let mut total: usize = 0;
        for (i, &n) in s.sizes.iter().enumerate() {
            dim(&format!("sizes[{i}]"), n)?;
        }
        for w in s.sizes.windows(2) {
            total = total
                .checked_add(w[0] * w[1] + w[1])
                .filter(|&t| t <= codec::MAX_PAYLOAD / 4)
                .ok_or_else(|| WireError::Dimensions("network too large".into()))?;
        }
        len("params", self.params.len(), total)?;
        finite("params", &self.params)?;
        if let Some(PolicyHead::SquashedGaussian {
            log_std_min,
            log_std_max,
        }) = self.head
        {
            finite("head", &[log_std_min, log_std_max])?;
            // The policy clamps its log std between them: reversed bounds
            // would panic the actor that installs these weights.
            if log_std_min > log_std_max {
                return Err(WireError::Dimensions(format!(
                    "a squashed-Gaussian head with log_std_min {log_std_min} above log_std_max {log_std_max}"
                )));
            }
            if !s.output_dim().is_multiple_of(2) {
                return Err(WireError::Dimensions(
                    "a squashed-Gaussian head needs an even output width".into(),
                ));
            }
        }
        if let Some(PolicyHead::Deterministic { noise_std }) = self.head {
            finite("head", &[noise_std])?;
            if noise_std < 0.0 {
                return Err(WireError::Dimensions(format!(
                    "a deterministic head with noise_std {noise_std} (zero or positive)"
                )));
            }
        }
        Ok(())
    }
}

/// A model's whole state (networks, optimiser moments, counters, random
/// stream: what a checkpoint holds of it) from the process that trains it
/// to those that follow it: a reward learner in its own process to the
/// policy learner (`run.reward_learner = "separate"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelState {
    pub model: String,
    /// Its updates so far: one new version per update.
    pub version: u64,
    /// Env steps consumed at the update that made it.
    pub trained_steps: u64,
    pub nets: Vec<Weights>,
    /// Named vectors (optimiser moments; counters and random streams as
    /// bit patterns, so not checked for finiteness).
    pub tensors: Vec<(String, Vec<f32>)>,
    /// Diagnostics of that update (metric name, value).
    pub metrics: Vec<(String, f64)>,
    /// Seconds spent updating it so far.
    pub fit_s: f64,
}

/// `ModelState` as schemas 3 and 4 wrote it (their `Weights`).
#[derive(Serialize, Deserialize)]
struct ModelStateV4 {
    model: String,
    version: u64,
    trained_steps: u64,
    nets: Vec<WeightsV4>,
    tensors: Vec<(String, Vec<f32>)>,
    metrics: Vec<(String, f64)>,
    fit_s: f64,
}

impl From<ModelStateV4> for ModelState {
    fn from(s: ModelStateV4) -> Self {
        ModelState {
            model: s.model,
            version: s.version,
            trained_steps: s.trained_steps,
            nets: s.nets.into_iter().map(Weights::from).collect(),
            tensors: s.tensors,
            metrics: s.metrics,
            fit_s: s.fit_s,
        }
    }
}

/// The longest fitting time a [`ModelState`] may claim: a century.
const MAX_FIT_S: f64 = 100.0 * 365.0 * 24.0 * 3600.0;

impl Message for ModelState {
    const KIND: Kind = Kind::State;
    fn decode_older(_schema: u16, body: &[u8]) -> Result<Self, WireError> {
        decode_as::<ModelStateV4, _>(body)
    }
    fn validate(&self) -> Result<(), WireError> {
        for net in &self.nets {
            net.validate()?;
        }
        let total = self.tensors.iter().map(|(_, t)| t.len()).sum::<usize>();
        if total > codec::MAX_PAYLOAD / 4 {
            return Err(WireError::Dimensions(format!("{total} tensor values")));
        }
        if !self.fit_s.is_finite() || self.metrics.iter().any(|(_, v)| !v.is_finite()) {
            return Err(WireError::NonFinite("metrics"));
        }
        // A time a follower turns into a `Duration`: negative or past a
        // century would panic there or mean nothing.
        if !(0.0..=MAX_FIT_S).contains(&self.fit_s) {
            return Err(WireError::Dimensions(format!("fit_s {}", self.fit_s)));
        }
        Ok(())
    }
}

/// `ModelWeights` as schemas 3 and 4 wrote them: no learner incarnation.
#[derive(Deserialize)]
struct ModelWeightsV4 {
    net: String,
    version: u64,
    spec: saferl_num::nn::ensemble::EnsembleSpec,
    members: Vec<MemberWeights>,
    input_mean: Vec<f32>,
    input_std: Vec<f32>,
    max_logvar: Vec<f32>,
    min_logvar: Vec<f32>,
    elites: Vec<u32>,
    holdout_mse: Vec<f32>,
    trained_steps: u64,
    fits: u64,
}

impl From<ModelWeightsV4> for ModelWeights {
    fn from(w: ModelWeightsV4) -> Self {
        ModelWeights {
            net: w.net,
            version: w.version,
            learner: UNKNOWN_LEARNER,
            spec: w.spec,
            members: w.members,
            input_mean: w.input_mean,
            input_std: w.input_std,
            max_logvar: w.max_logvar,
            min_logvar: w.min_logvar,
            elites: w.elites,
            holdout_mse: w.holdout_mse,
            trained_steps: w.trained_steps,
            fits: w.fits,
        }
    }
}

impl Message for ModelWeights {
    const KIND: Kind = Kind::Model;
    fn decode_older(_schema: u16, body: &[u8]) -> Result<Self, WireError> {
        decode_as::<ModelWeightsV4, _>(body)
    }
    fn validate(&self) -> Result<(), WireError> {
        let s = &self.spec;
        dim("obs_dim", s.obs_dim)?;
        dim("act_dim", s.act_dim)?;
        if s.hidden.is_empty() || s.hidden.len() > 62 {
            return Err(WireError::Dimensions(format!(
                "{} hidden layers",
                s.hidden.len()
            )));
        }
        for (i, &h) in s.hidden.iter().enumerate() {
            dim(&format!("hidden[{i}]"), h)?;
        }
        if self.members.is_empty() || self.members.len() > 64 {
            return Err(WireError::Dimensions(format!(
                "{} members",
                self.members.len()
            )));
        }
        let want = s.member_spec();
        let mut total: usize = 0;
        for w in want.sizes.windows(2) {
            total = total
                .checked_add(w[0] * w[1] + w[1])
                .filter(|&t| t <= codec::MAX_PAYLOAD / 4)
                .ok_or_else(|| WireError::Dimensions("member network too large".into()))?;
        }
        for (i, m) in self.members.iter().enumerate() {
            if m.spec != want {
                return Err(WireError::Dimensions(format!(
                    "member {i} has sizes {:?}, the ensemble spec needs {:?}",
                    m.spec.sizes, want.sizes
                )));
            }
            len("member params", m.params.len(), total)?;
            finite("member params", &m.params)?;
        }
        let (din, d) = (s.input_dim(), s.target_dim());
        len("input_mean", self.input_mean.len(), din)?;
        len("input_std", self.input_std.len(), din)?;
        finite("input_mean", &self.input_mean)?;
        finite("input_std", &self.input_std)?;
        if self.input_std.iter().any(|&v| v <= 0.0) {
            return Err(WireError::Dimensions("input_std must be positive".into()));
        }
        len("max_logvar", self.max_logvar.len(), d)?;
        len("min_logvar", self.min_logvar.len(), d)?;
        finite("max_logvar", &self.max_logvar)?;
        finite("min_logvar", &self.min_logvar)?;
        if self
            .min_logvar
            .iter()
            .zip(&self.max_logvar)
            .any(|(lo, hi)| lo >= hi)
        {
            return Err(WireError::Dimensions(
                "min_logvar must be below max_logvar".into(),
            ));
        }
        if self.elites.is_empty() || self.elites.len() > self.members.len() {
            return Err(WireError::Dimensions(format!(
                "{} elites of {} members",
                self.elites.len(),
                self.members.len()
            )));
        }
        for (i, &e) in self.elites.iter().enumerate() {
            if e as usize >= self.members.len() || self.elites[..i].contains(&e) {
                return Err(WireError::Dimensions(format!(
                    "elite {e} is out of range or repeated"
                )));
            }
        }
        len("holdout_mse", self.holdout_mse.len(), self.members.len())?;
        if self.holdout_mse.iter().any(|v| v.is_infinite()) {
            return Err(WireError::NonFinite("holdout_mse"));
        }
        Ok(())
    }
}

/// Scalar metrics from one role instance at one point in training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub role: String,
    pub id: u32,
    pub env_steps: u64,
    pub updates: u64,
    pub wall_s: f64,
    pub values: Vec<(String, f64)>,
}

impl Metrics {
    /// Only finite values cross the wire: a diverging loss is dropped here
    /// (and logged) rather than making the whole message invalid.
    pub fn push(&mut self, name: &str, value: f64) {
        if value.is_finite() {
            self.values.push((name.to_string(), value));
        } else {
            tracing::warn!(metric = name, value, "dropping a non-finite metric");
        }
    }
    pub fn get(&self, name: &str) -> Option<f64> {
        self.values.iter().find(|(n, _)| n == name).map(|(_, v)| *v)
    }
}

impl Message for Metrics {
    const KIND: Kind = Kind::Metrics;
    fn validate(&self) -> Result<(), WireError> {
        if !self.wall_s.is_finite() || self.values.iter().any(|(_, v)| !v.is_finite()) {
            return Err(WireError::NonFinite("values"));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Control {
    /// The learner has consumed `consumed_steps` of `actor`'s steps and, if it
    /// published weights for them, their version is `weights_version`.
    /// `learner` is the learner's incarnation (its liveliness token's id).
    Ack {
        actor: u32,
        consumed_steps: u64,
        weights_version: u64,
        learner: u32,
    },
    /// Every role should finish up: from the learner of incarnation `learner`.
    Stop { reason: String, learner: u32 },
    /// An on-policy learner (`control/collect`) wants `steps` env steps of
    /// the policy of `weights_version`, over all actors: each actor acts
    /// with exactly that version for its share, then waits for the next
    /// request. Off-policy learners never send one.
    Collect { weights_version: u64, steps: u64 },
}

impl Control {
    /// What the message is, for errors and logs.
    pub fn name(&self) -> &'static str {
        match self {
            Control::Ack { .. } => "an acknowledgement",
            Control::Stop { .. } => "a stop",
            Control::Collect { .. } => "a collection request",
        }
    }
}

/// `Control` as schema 3 wrote it: no learner incarnation.
#[derive(Serialize, Deserialize)]
enum ControlV3 {
    Ack {
        actor: u32,
        consumed_steps: u64,
        weights_version: u64,
    },
    Stop {
        reason: String,
    },
    Collect {
        weights_version: u64,
        steps: u64,
    },
}

/// The learner a schema-3 stop or acknowledgement is taken to be from: none
/// that a live run knows (incarnations are drawn from the clock).
pub const UNKNOWN_LEARNER: u32 = 0;

impl Message for Control {
    const KIND: Kind = Kind::Control;
    fn decode_older(schema: u16, body: &[u8]) -> Result<Self, WireError> {
        if schema >= 4 {
            return codec::decode_exact(body).map_err(WireError::Malformed);
        }
        Ok(
            match codec::decode_exact::<ControlV3>(body).map_err(WireError::Malformed)? {
                ControlV3::Ack {
                    actor,
                    consumed_steps,
                    weights_version,
                } => Control::Ack {
                    actor,
                    consumed_steps,
                    weights_version,
                    learner: UNKNOWN_LEARNER,
                },
                ControlV3::Stop { reason } => Control::Stop {
                    reason,
                    learner: UNKNOWN_LEARNER,
                },
                ControlV3::Collect {
                    weights_version,
                    steps,
                } => Control::Collect {
                    weights_version,
                    steps,
                },
            },
        )
    }
    fn validate(&self) -> Result<(), WireError> {
        match self {
            Control::Collect { steps, .. } if *steps == 0 || *steps > MAX_STEPS => Err(
                WireError::Dimensions(format!("a collection request for {steps} steps")),
            ),
            _ => Ok(()),
        }
    }
}

/// Most env steps one collection request may ask for.
pub const MAX_STEPS: u64 = 1 << 24;

/// The learner asks the evaluator (`control/eval`) to evaluate exactly these
/// weights, at this point of training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRequest {
    pub env_steps: u64,
    pub updates: u64,
    /// The run's last evaluation: the learner waits for its answer.
    pub last: bool,
    /// The acting policy (net `actor`) to evaluate.
    pub weights: Weights,
}

/// `EvalRequest` as schemas 3 and 4 wrote it (their `Weights`).
#[derive(Deserialize)]
struct EvalRequestV4 {
    env_steps: u64,
    updates: u64,
    last: bool,
    weights: WeightsV4,
}

impl From<EvalRequestV4> for EvalRequest {
    fn from(r: EvalRequestV4) -> Self {
        EvalRequest {
            env_steps: r.env_steps,
            updates: r.updates,
            last: r.last,
            weights: r.weights.into(),
        }
    }
}

impl Message for EvalRequest {
    const KIND: Kind = Kind::EvalRequest;
    fn decode_older(_schema: u16, body: &[u8]) -> Result<Self, WireError> {
        decode_as::<EvalRequestV4, _>(body)
    }
    fn validate(&self) -> Result<(), WireError> {
        if self.weights.head.is_none() {
            return Err(WireError::Dimensions(
                "an evaluation needs a policy head".into(),
            ));
        }
        self.weights.validate()
    }
}

/// An evaluator's answer (`eval/<evaluator>`): deterministic episodes of the
/// requested weights, through the planner for LOOP.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub evaluator: u32,
    pub env_steps: u64,
    pub updates: u64,
    pub weights_version: u64,
    pub last: bool,
    /// Per episode of the policy the run is judged by (the MPC policy with LOOP).
    pub returns: Vec<f64>,
    pub costs: Vec<f64>,
    pub lengths: Vec<u64>,
    /// LOOP: the parameterised actor alone; empty for model-free runs.
    pub actor_returns: Vec<f64>,
    /// LOOP: evaluation steps the planner did not answer in time.
    pub plan_fallbacks: u64,
}

impl Message for Evaluation {
    const KIND: Kind = Kind::Evaluation;
    fn validate(&self) -> Result<(), WireError> {
        let n = self.returns.len();
        if n > MAX_DIM || self.actor_returns.len() > MAX_DIM {
            return Err(WireError::Dimensions(format!("{n} episodes")));
        }
        len("costs", self.costs.len(), n)?;
        len("lengths", self.lengths.len(), n)?;
        let finite64 = |xs: &[f64]| xs.iter().all(|x| x.is_finite());
        if !finite64(&self.returns) || !finite64(&self.costs) || !finite64(&self.actor_returns) {
            return Err(WireError::NonFinite("episode returns"));
        }
        Ok(())
    }
}

/// A planner query from one actor's environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanRequest {
    pub actor: u32,
    pub env_index: u32,
    pub episode: u64,
    pub step: u64,
    pub obs: Vec<f32>,
    /// Sample the executed sequence (training) rather than take the mean (evaluation).
    pub explore: bool,
}

impl Message for PlanRequest {
    const KIND: Kind = Kind::PlanRequest;
    fn validate(&self) -> Result<(), WireError> {
        dim("obs", self.obs.len())?;
        Ok(finite("obs", &self.obs)?)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanReply {
    /// The planner that made it (its liveliness token's id): actors take
    /// plans only from the run's planners.
    pub planner: u32,
    pub action: Vec<f32>,
    pub predicted_return: f32,
    /// Thesis figure 2.7: the fraction of the actor's own sequences that made
    /// the elites, averaged over the iterations.
    pub actor_elite_fraction: f32,
    /// L2 distance between the planned action and the actor policy's action.
    pub actor_distance: f32,
    pub model_version: u64,
    pub policy_version: u64,
    pub value_version: u64,
}

/// `PlanReply` as schemas 3 and 4 wrote it: no planner.
#[derive(Deserialize)]
struct PlanReplyV4 {
    action: Vec<f32>,
    predicted_return: f32,
    actor_elite_fraction: f32,
    actor_distance: f32,
    model_version: u64,
    policy_version: u64,
    value_version: u64,
}

/// The planner a schema-4 plan is taken to be from: none a live run knows
/// (planner ids count from 0, so the largest id).
pub const UNKNOWN_PLANNER: u32 = u32::MAX;

impl From<PlanReplyV4> for PlanReply {
    fn from(r: PlanReplyV4) -> Self {
        PlanReply {
            planner: UNKNOWN_PLANNER,
            action: r.action,
            predicted_return: r.predicted_return,
            actor_elite_fraction: r.actor_elite_fraction,
            actor_distance: r.actor_distance,
            model_version: r.model_version,
            policy_version: r.policy_version,
            value_version: r.value_version,
        }
    }
}

impl Message for PlanReply {
    const KIND: Kind = Kind::PlanReply;
    fn decode_older(_schema: u16, body: &[u8]) -> Result<Self, WireError> {
        decode_as::<PlanReplyV4, _>(body)
    }
    fn validate(&self) -> Result<(), WireError> {
        dim("action", self.action.len())?;
        finite("action", &self.action)?;
        finite(
            "diagnostics",
            &[
                self.predicted_return,
                self.actor_elite_fraction,
                self.actor_distance,
            ],
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use saferl_num::nn::ensemble::{Ensemble, EnsembleConfig, EnsembleSpec};
    use saferl_num::nn::Activation;
    use saferl_num::rng::Rng;

    /// Forged heads that would panic or misbehave in the actor that installs
    /// them are refused on decode, as malformed weights are.
    #[test]
    fn weights_with_reversed_head_bounds_or_negative_noise_are_refused() {
        let spec = MlpSpec::new(vec![3, 4, 2], Activation::Relu, Activation::Identity);
        let weights = |head| Weights {
            net: "actor".into(),
            version: 1,
            learner: 7,
            params: vec![0.1; spec.num_params()],
            spec: spec.clone(),
            head: Some(head),
            trained_steps: 0,
            updates: 0,
        };
        let good = weights(PolicyHead::SquashedGaussian {
            log_std_min: -5.0,
            log_std_max: 2.0,
        });
        assert!(good.validate().is_ok());
        let reversed = weights(PolicyHead::SquashedGaussian {
            log_std_min: 2.0,
            log_std_max: -5.0,
        });
        let err = decode::<Weights>(&encode(&reversed))
            .unwrap_err()
            .to_string();
        assert!(err.contains("above log_std_max"), "{err}");
        let noisy = weights(PolicyHead::Deterministic { noise_std: -0.1 });
        assert!(noisy.validate().is_err());
        assert!(weights(PolicyHead::Deterministic { noise_std: 0.0 })
            .validate()
            .is_ok());
    }

    fn sample_model() -> ModelWeights {
        let spec = EnsembleSpec {
            obs_dim: 2,
            act_dim: 1,
            predict_cost: false,
            hidden: vec![3],
            activation: Activation::Silu,
        };
        let ms = spec.member_spec();
        ModelWeights {
            net: "dynamics".into(),
            version: 2,
            learner: 7,
            members: (0..2)
                .map(|i| MemberWeights {
                    params: vec![0.01 * i as f32; ms.num_params()],
                    spec: ms.clone(),
                })
                .collect(),
            spec,
            input_mean: vec![0.0; 3],
            input_std: vec![1.0; 3],
            max_logvar: vec![0.5; 3],
            min_logvar: vec![-10.0; 3],
            elites: vec![1],
            holdout_mse: vec![0.1, 0.05],
            trained_steps: 250,
            fits: 1,
        }
    }

    pub(crate) fn sample_messages() -> Vec<Vec<u8>> {
        let env = EnvSpec {
            name: "pendulum".into(),
            obs_dim: 3,
            act_dim: 1,
            obs_low: vec![-1.0, -1.0, -8.0],
            obs_high: vec![1.0, 1.0, 8.0],
            act_low: vec![-2.0],
            act_high: vec![2.0],
            horizon: 200,
            has_cost: false,
        };
        let mut batch = TransitionBatch::new(0, 3, 1);
        for i in 0..4 {
            batch.push(
                &[0.1, 0.2, i as f32],
                &[0.5],
                -1.0,
                0.0,
                &[0.2, 0.3, 0.4],
                false,
                i == 3,
                7,
                2,
            );
        }
        let spec = MlpSpec::new(vec![3, 4, 2], Activation::Relu, Activation::Identity);
        let weights = Weights {
            net: "actor".into(),
            version: 3,
            learner: 7,
            params: vec![0.1; spec.num_params()],
            spec,
            head: Some(PolicyHead::SquashedGaussian {
                log_std_min: -20.0,
                log_std_max: 2.0,
            }),
            trained_steps: 10,
            updates: 5,
        };
        vec![
            encode(&ActorSpec {
                actor: 1,
                num_envs: 2,
                seed: 9,
                env,
            }),
            encode(&batch),
            encode(&EpisodeSummary {
                actor: 0,
                episode: 1,
                env_index: 0,
                ret: -120.5,
                cost: 0.0,
                length: 200,
                env_steps: 400,
                policy_version: 3,
                terminated: false,
            }),
            encode(&weights),
            encode(&EvalRequest {
                env_steps: 1000,
                updates: 500,
                last: false,
                weights: weights.clone(),
            }),
            encode(&Evaluation {
                evaluator: 0,
                env_steps: 1000,
                updates: 500,
                weights_version: 3,
                last: true,
                returns: vec![-150.0, -120.5],
                costs: vec![0.0, 1.0],
                lengths: vec![200, 200],
                actor_returns: vec![],
                plan_fallbacks: 0,
            }),
            encode(&Metrics {
                role: "learner".into(),
                id: 0,
                env_steps: 10,
                updates: 3,
                wall_s: 1.5,
                values: vec![("critic_loss".into(), 0.25)],
            }),
            encode(&Control::Ack {
                actor: 0,
                consumed_steps: 50,
                weights_version: 1,
                learner: 7,
            }),
            encode(&PlanRequest {
                actor: 0,
                env_index: 0,
                episode: 0,
                step: 0,
                obs: vec![0.0; 3],
                explore: true,
            }),
            encode(&sample_model()),
            encode(&ModelState {
                model: "reward".into(),
                version: 2,
                trained_steps: 5000,
                nets: vec![weights.clone()],
                tensors: vec![(
                    "reward.version".into(),
                    vec![f32::from_bits(0x7fc0_0001), 0.0],
                )],
                metrics: vec![("state_fkl".into(), 0.5)],
                fit_s: 1.25,
            }),
            encode(&PlanReply {
                planner: 0,
                action: vec![0.1],
                predicted_return: 1.0,
                actor_elite_fraction: 0.5,
                actor_distance: 0.1,
                model_version: 1,
                policy_version: 1,
                value_version: 1,
            }),
        ]
    }

    #[test]
    fn every_message_round_trips() {
        for bytes in sample_messages() {
            let msg = decode_any(&bytes).expect("valid message decodes");
            let again = match &msg {
                AnyMessage::Spec(m) => encode(m),
                AnyMessage::Transitions(m) => encode(m),
                AnyMessage::Episode(m) => encode(m),
                AnyMessage::Weights(m) => encode(m),
                AnyMessage::Metrics(m) => encode(m),
                AnyMessage::Control(m) => encode(m),
                AnyMessage::PlanRequest(m) => encode(m),
                AnyMessage::PlanReply(m) => encode(m),
                AnyMessage::Model(m) => encode(m),
                AnyMessage::EvalRequest(m) => encode(m),
                AnyMessage::Evaluation(m) => encode(m),
                AnyMessage::State(m) => encode(m),
            };
            assert_eq!(bytes, again);
        }
    }

    /// A model state's networks are checked as weights are; its tensors
    /// (counters as bit patterns) only for their total size.
    #[test]
    fn model_states_are_checked() {
        let spec = MlpSpec::new(vec![2, 3, 1], Activation::Relu, Activation::Identity);
        let net = |v: f32| Weights {
            net: "reward".into(),
            version: 1,
            learner: 7,
            params: vec![v; spec.num_params()],
            spec: spec.clone(),
            head: None,
            trained_steps: 0,
            updates: 1,
        };
        let ok = ModelState {
            model: "reward".into(),
            version: 1,
            trained_steps: 300,
            nets: vec![net(0.5)],
            tensors: vec![("reward.rng.0".into(), vec![f32::from_bits(0x7fc0_0001)])],
            metrics: vec![("state_fkl".into(), 1.0)],
            fit_s: 0.1,
        };
        assert!(decode::<ModelState>(&encode(&ok)).is_ok());
        let mut nan = ok.clone();
        nan.nets = vec![net(f32::NAN)];
        let mut short = ok.clone();
        short.nets[0].params.pop();
        let mut metric = ok.clone();
        metric.metrics[0].1 = f64::INFINITY;
        let mut negative = ok.clone();
        negative.fit_s = -1.0;
        let mut huge = ok.clone();
        huge.fit_s = 1e300;
        for bad in [nan, short, metric, negative, huge] {
            assert!(decode::<ModelState>(&encode(&bad)).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn evaluations_are_checked() {
        let ok = Evaluation {
            evaluator: 0,
            env_steps: 1,
            updates: 1,
            weights_version: 1,
            last: false,
            returns: vec![1.0, 2.0],
            costs: vec![0.0, 0.0],
            lengths: vec![5, 5],
            actor_returns: vec![],
            plan_fallbacks: 0,
        };
        assert!(ok.validate().is_ok());
        let mut bad = ok.clone();
        bad.costs.pop();
        assert!(decode::<Evaluation>(&encode(&bad)).is_err());
        let mut bad = ok;
        bad.returns[1] = f64::NAN;
        assert!(decode::<Evaluation>(&encode(&bad)).is_err());
    }

    /// Infinite observation bounds survive both the wire and JSON (checkpoints).
    #[test]
    fn infinite_bounds_round_trip_in_binary_and_json() {
        let spec = EnvSpec {
            name: "x".into(),
            obs_dim: 2,
            act_dim: 1,
            obs_low: vec![f32::NEG_INFINITY, -1.5],
            obs_high: vec![f32::INFINITY, 2.0],
            act_low: vec![-1.0],
            act_high: vec![1.0],
            horizon: 10,
            has_cost: false,
        };
        let json = serde_json::to_string(&spec).unwrap();
        assert!(json.contains("\"-inf\"") && json.contains("-1.5"), "{json}");
        assert_eq!(serde_json::from_str::<EnvSpec>(&json).unwrap(), spec);
        let msg = ActorSpec {
            actor: 0,
            num_envs: 1,
            seed: 0,
            env: spec.clone(),
        };
        assert_eq!(decode::<ActorSpec>(&encode(&msg)).unwrap().env, spec);
    }

    #[test]
    fn wrong_kind_schema_and_trailing_bytes_are_rejected() {
        let msgs = sample_messages();
        assert!(matches!(
            decode::<Weights>(&msgs[1]),
            Err(WireError::WrongKind { .. })
        ));
        // Schema 3 (the recordings before 4): read, control messages from
        // no learner; older than that, refused.
        fn older<T: Serialize>(schema: u16, kind: Kind, body: &T) -> Vec<u8> {
            let mut out = Vec::new();
            codec::encode_into(&Header { schema, kind }, &mut out).unwrap();
            codec::encode_into(body, &mut out).unwrap();
            out
        }
        let stop = older(
            3,
            Kind::Control,
            &ControlV3::Stop {
                reason: "old".into(),
            },
        );
        assert_eq!(
            decode::<Control>(&stop).unwrap(),
            Control::Stop {
                reason: "old".into(),
                learner: UNKNOWN_LEARNER
            }
        );
        let ack = older(
            3,
            Kind::Control,
            &ControlV3::Ack {
                actor: 2,
                consumed_steps: 50,
                weights_version: 3,
            },
        );
        assert!(matches!(
            decode_any(&ack).unwrap(),
            AnyMessage::Control(Control::Ack {
                actor: 2,
                consumed_steps: 50,
                learner: UNKNOWN_LEARNER,
                ..
            })
        ));
        // Schema 4 (the recordings before 5): control messages as they are,
        // weights (alone and in a model's state) from no learner.
        let stop4 = older(
            4,
            Kind::Control,
            &Control::Stop {
                reason: "four".into(),
                learner: 9,
            },
        );
        assert_eq!(
            decode::<Control>(&stop4).unwrap(),
            Control::Stop {
                reason: "four".into(),
                learner: 9
            }
        );
        let spec = MlpSpec::new(vec![2, 3, 1], Activation::Relu, Activation::Identity);
        let net4 = || WeightsV4 {
            net: "reward".into(),
            version: 3,
            params: vec![0.25; spec.num_params()],
            spec: spec.clone(),
            head: None,
            trained_steps: 10,
            updates: 3,
        };
        let w = decode::<Weights>(&older(4, Kind::Weights, &net4())).unwrap();
        assert_eq!((w.learner, w.version, w.updates), (UNKNOWN_LEARNER, 3, 3));
        let state4 = ModelStateV4 {
            model: "reward".into(),
            version: 3,
            trained_steps: 10,
            nets: vec![net4()],
            tensors: vec![("m".into(), vec![1.0])],
            metrics: vec![],
            fit_s: 1.0,
        };
        let state = decode::<ModelState>(&older(4, Kind::State, &state4)).unwrap();
        assert_eq!(state.nets, vec![w]);
        let mut old_batch = msgs[1].clone();
        old_batch[0] = 3;
        assert_eq!(
            decode::<TransitionBatch>(&old_batch).unwrap(),
            decode::<TransitionBatch>(&msgs[1]).unwrap()
        );
        old_batch[0] = 2;
        assert!(matches!(
            decode::<TransitionBatch>(&old_batch),
            Err(WireError::Schema { got: 2, .. })
        ));
        let mut future = msgs[1].clone();
        future[0] = SCHEMA_VERSION as u8 + 1; // the next schema version (one varint byte)
        assert!(matches!(
            decode::<TransitionBatch>(&future),
            Err(WireError::Schema { got, .. }) if got == SCHEMA_VERSION + 1
        ));
        let mut long = msgs[1].clone();
        long.push(0);
        assert!(matches!(
            decode::<TransitionBatch>(&long),
            Err(WireError::Malformed(_))
        ));
    }

    #[test]
    fn nan_and_bad_shapes_are_rejected() {
        let mut batch = TransitionBatch::new(0, 2, 1);
        batch.push(
            &[0.0, 0.0],
            &[0.0],
            1.0,
            0.0,
            &[0.0, 0.0],
            false,
            false,
            0,
            0,
        );
        batch.reward[0] = f32::NAN;
        assert_eq!(
            decode::<TransitionBatch>(&encode(&batch)),
            Err(WireError::NonFinite("reward"))
        );
        batch.reward[0] = 1.0;
        batch.obs.push(1.0);
        assert!(matches!(
            decode::<TransitionBatch>(&encode(&batch)),
            Err(WireError::Dimensions(_))
        ));
        batch.obs.pop();
        batch.action[0] = f32::INFINITY;
        assert_eq!(
            decode::<TransitionBatch>(&encode(&batch)),
            Err(WireError::NonFinite("action"))
        );
        batch.action[0] = 0.0;
        assert!(decode::<TransitionBatch>(&encode(&batch)).is_ok());
        assert!(batch.check_dims(3, 1).is_err());
        // Behaviour log-densities: none, or one finite value per transition.
        batch.behaviour_logp = vec![-1.0, -2.0];
        assert!(matches!(
            decode::<TransitionBatch>(&encode(&batch)),
            Err(WireError::Dimensions(_))
        ));
        batch.behaviour_logp = vec![f32::NAN];
        assert_eq!(
            decode::<TransitionBatch>(&encode(&batch)),
            Err(WireError::NonFinite("behaviour_logp"))
        );
        batch.behaviour_logp = vec![-1.0];
        assert!(decode::<TransitionBatch>(&encode(&batch)).is_ok());
        // A collection request must ask for some steps, and not absurdly many.
        for steps in [0, MAX_STEPS + 1] {
            let c = Control::Collect {
                weights_version: 1,
                steps,
            };
            assert!(matches!(
                decode::<Control>(&encode(&c)),
                Err(WireError::Dimensions(_))
            ));
        }
    }

    /// Fuzz the decoder: arbitrary bytes, and valid messages with bytes flipped,
    /// cut or inserted. It must return (Ok or Err), never panic, never hang.
    #[test]
    fn decoder_survives_arbitrary_bytes() {
        let seeds = sample_messages();
        let mut rng = Rng::new(1234);
        let mut decoded_ok = 0usize;
        for round in 0..200_000 {
            let bytes: Vec<u8> = if round % 4 == 0 {
                let n = rng.below(64) as usize;
                (0..n).map(|_| rng.next_u64() as u8).collect()
            } else {
                let mut b = seeds[rng.below(seeds.len() as u64) as usize].clone();
                for _ in 0..=rng.below(4) {
                    if b.is_empty() {
                        break;
                    }
                    let at = rng.below(b.len() as u64) as usize;
                    match rng.below(4) {
                        0 => b[at] ^= 1 << rng.below(8),
                        1 => b.truncate(at),
                        2 => b.insert(at, rng.next_u64() as u8),
                        // A huge length prefix in the middle of a message.
                        _ => b
                            .splice(at..at, [0xfc, 0xff, 0xff, 0xff, 0x7f])
                            .for_each(drop),
                    }
                }
                b
            };
            if decode_any(&bytes).is_ok() {
                decoded_ok += 1;
            }
        }
        // Sanity: the mutations are not all fatal (else the test proves little).
        assert!(
            decoded_ok > 100,
            "only {decoded_ok} mutated messages decoded"
        );
    }

    #[test]
    fn model_weights_round_trip_and_are_checked() {
        let mut rng = Rng::new(9);
        let cfg = EnsembleConfig {
            members: 4,
            elites: 3,
            hidden: vec![24, 24],
            weight_decay: vec![0.0; 3],
            ..Default::default()
        };
        let ens = Ensemble::new(4, 2, true, cfg.clone(), &mut rng);
        let w = ens.to_weights(12, 3400);
        let bytes = encode(&w);
        let back: ModelWeights = decode(&bytes).expect("decodes");
        // (Bytes, not PartialEq: the holdout losses are NaN before a fit.)
        assert_eq!(encode(&back), bytes);
        assert_eq!(
            Ensemble::from_weights(&back, cfg).unwrap().elites(),
            ens.elites()
        );
        // An elite index out of range is refused, and so is a NaN parameter.
        let mut bad = w.clone();
        bad.elites[0] = 9;
        assert!(decode::<ModelWeights>(&encode(&bad)).is_err());
        let mut bad = w;
        bad.members[1].params[3] = f32::NAN;
        assert!(decode::<ModelWeights>(&encode(&bad)).is_err());
    }
}
