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
use saferl_bus::{decode_counted, Members, Rejects};
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{self as wire, PlanReply, PlanRequest, WireError};
use zenoh::{Session, Wait};

pub struct PlanClient {
    session: Session,
    key: String,
    /// The run's planners: plans come from them or are rejected.
    planners: Members,
    planner_alive: String,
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
        keys: &Keys,
        timeout: Duration,
        act_dim: usize,
        rejects: Arc<Rejects>,
    ) -> Result<Self> {
        let planner_alive = keys.alive_any(Role::Planner);
        Ok(PlanClient {
            session: session.clone(),
            key: keys.plan(),
            planners: Members::watch(session, &planner_alive)?,
            planner_alive,
            timeout,
            act_dim,
            rejects,
            answered: 0,
            fallbacks: 0,
        })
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
                // Every reply, as it comes: consolidated, a stranger's
                // could be the one kept of the replies on `plan`.
                .consolidation(zenoh::query::ConsolidationMode::None)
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
                    let (key, bytes) = (sample.key_expr().as_str(), sample.payload().to_bytes());
                    got = decode_counted::<PlanReply>(key, &bytes, &self.rejects, &check);
                    // Only a plan of one of the run's planners (asked
                    // about here, off zenoh's callbacks, when not yet seen).
                    if let Some(r) = &got {
                        let patience = Duration::from_secs(1);
                        let from = self.planners.check_asking(
                            &self.session,
                            &self.planner_alive,
                            r.planner,
                            patience,
                        );
                        if let Err(e) = from {
                            self.rejects.reject(key, &e);
                            got = None;
                        }
                    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use saferl_bus::{declare_alive, NetOptions};

    fn plan(planner: u32, action: f32) -> Vec<u8> {
        wire::encode(&PlanReply {
            planner,
            action: vec![action],
            predicted_return: 0.0,
            actor_elite_fraction: 0.0,
            actor_distance: 0.0,
            model_version: 1,
            policy_version: 1,
            value_version: 1,
        })
    }

    /// A stranger answering every plan query first (no planner token of its
    /// id) loses to the run's planner: its plan is rejected and counted,
    /// the planner's is taken; asked about once, it costs no query again.
    #[test]
    fn plans_come_only_from_the_runs_planners() {
        let session = NetOptions::embedded().open().unwrap();
        let keys = Keys::new("plan-client-test").unwrap();
        let _stranger = session
            .declare_queryable(keys.plan())
            .callback(|q| q.reply(q.key_expr().clone(), plan(9, 0.9)).wait().unwrap())
            .wait()
            .unwrap();
        let _token = declare_alive(&session, keys.alive(Role::Planner, 0)).unwrap();
        let _planner = session
            .declare_queryable(keys.plan())
            .callback(|q| {
                std::thread::spawn(move || {
                    std::thread::sleep(Duration::from_millis(100));
                    q.reply(q.key_expr().clone(), plan(0, -0.5)).wait().unwrap()
                });
            })
            .wait()
            .unwrap();
        let rejects = Rejects::new();
        let timeout = Duration::from_secs(5);
        let mut client = PlanClient::new(&session, &keys, timeout, 1, rejects.clone()).unwrap();
        let request = PlanRequest {
            actor: 0,
            env_index: 0,
            episode: 0,
            step: 0,
            obs: vec![0.0; 3],
            explore: false,
        };
        let mut replies = Vec::new();
        for round in 1..=3u64 {
            let t = Instant::now();
            client
                .plan(std::slice::from_ref(&request), &mut replies)
                .unwrap();
            let got = replies[0].as_ref().expect("the planner's plan");
            assert_eq!((got.planner, got.action[0]), (0, -0.5));
            assert_eq!(rejects.total(), round, "the stranger's plan, rejected");
            if round > 1 {
                assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
            }
        }
    }
}
