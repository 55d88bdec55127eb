//! Asking the planner for actions (LOOP mode), with a deadline: actors use
//! it to act, learners to evaluate the MPC policy.
//!
//! All copies' queries go out at once so that the planner can batch them
//! into one ensemble pass; a copy whose reply does not arrive in time (or
//! is an error, or does not validate) is reported as `None`, and the actor
//! acts with its own policy there. A planner restart therefore never stalls
//! a run: it only shows as fallbacks.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::policy::Policy;
use crate::rng::Rng;
use anyhow::{anyhow, Result};
use saferl_bus::{decode_counted, Rejects};
use saferl_wire::{self as wire, PlanReply, PlanRequest, WireError};
use zenoh::{Session, Wait};

pub struct PlanClient {
    session: Session,
    key: String,
    timeout: Duration,
    act_dim: usize,
    rejects: Arc<Rejects>,
    /// Queries answered in time with a valid plan.
    pub answered: u64,
    /// Queries that fell back to the actor's own policy.
    pub fallbacks: u64,
}

impl PlanClient {
    pub fn new(
        session: &Session,
        key: String,
        timeout: Duration,
        act_dim: usize,
        rejects: Arc<Rejects>,
    ) -> Self {
        PlanClient {
            session: session.clone(),
            key,
            timeout,
            act_dim,
            rejects,
            answered: 0,
            fallbacks: 0,
        }
    }

    /// One reply (or `None`) per request, in order.
    pub fn plan(
        &mut self,
        requests: &[PlanRequest],
        replies: &mut Vec<Option<PlanReply>>,
    ) -> Result<()> {
        replies.clear();
        let deadline = Instant::now() + self.timeout;
        let mut pending = Vec::with_capacity(requests.len());
        for r in requests {
            let handler = self
                .session
                .get(self.key.as_str())
                .payload(wire::encode(r))
                .timeout(self.timeout)
                .wait()
                .map_err(|e| anyhow!("plan query: {e}"))?;
            pending.push(handler);
        }
        let act_dim = self.act_dim;
        let check = move |_: &str, r: &PlanReply| {
            if r.action.len() == act_dim {
                Ok(())
            } else {
                Err(WireError::Dimensions(format!(
                    "plan has {} action dimensions, the environment {act_dim}",
                    r.action.len()
                )))
            }
        };
        for handler in pending {
            let mut got = None;
            // The first valid reply wins; an error reply or the end of the
            // query (no planner) ends the wait at once.
            while let Ok(Some(reply)) = handler.recv_deadline(deadline) {
                if let Ok(sample) = reply.result() {
                    let bytes = sample.payload().to_bytes();
                    got = decode_counted::<PlanReply>(
                        sample.key_expr().as_str(),
                        &bytes,
                        &self.rejects,
                        &check,
                    );
                }
                if got.is_some() {
                    break;
                }
            }
            if got.is_some() {
                self.answered += 1;
            } else {
                self.fallbacks += 1;
            }
            replies.push(got);
        }
        Ok(())
    }
}

/// Something that maps observations to actions in [-1, 1]: a policy network,
/// or the planner with the policy as its fallback.
pub trait Act {
    /// `obs` holds one observation; `out` receives one action.
    fn act(&mut self, obs: &[f32], out: &mut [f32]);
    /// A new episode starts (planners drop their warm start).
    fn begin_episode(&mut self) {}
}

impl Act for Policy {
    fn act(&mut self, obs: &[f32], out: &mut [f32]) {
        let mut no_noise = Rng::new(0);
        Policy::act(self, obs, false, &mut no_noise, out);
    }
}

/// The MPC policy for evaluation: ask the planner (mean of the final
/// distribution, no exploration), act with the policy where it does not answer.
pub struct PlannedPolicy {
    pub client: PlanClient,
    pub fallback: Policy,
    /// Identifies this evaluator's queries (warm starts are per actor and episode).
    pub actor: u32,
    episode: u64,
    step: u64,
    requests: Vec<PlanRequest>,
    replies: Vec<Option<PlanReply>>,
}

impl PlannedPolicy {
    pub fn new(client: PlanClient, fallback: Policy, actor: u32) -> Self {
        PlannedPolicy {
            client,
            fallback,
            actor,
            episode: 0,
            step: 0,
            requests: Vec::with_capacity(1),
            replies: Vec::with_capacity(1),
        }
    }
}

impl Act for PlannedPolicy {
    fn act(&mut self, obs: &[f32], out: &mut [f32]) {
        self.requests.clear();
        self.requests.push(PlanRequest {
            actor: self.actor,
            env_index: 0,
            episode: self.episode,
            step: self.step,
            obs: obs.to_vec(),
            explore: false,
        });
        self.step += 1;
        let planned = self.client.plan(&self.requests, &mut self.replies).is_ok();
        match self.replies.first() {
            Some(Some(r)) if planned => out.copy_from_slice(&r.action),
            _ => Act::act(&mut self.fallback, obs, out),
        }
    }

    fn begin_episode(&mut self) {
        self.episode += 1;
        self.step = 0;
    }
}
