//! The key space of a run, built in one place: `saferl/<run>/...`.

use std::fmt;

/// Key expressions of one run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

/// Roles, as they appear in keys and liveliness tokens.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Actor,
    Learner,
    Planner,
    Recorder,
    Evaluator,
    RewardLearner,
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Role::Actor => "actor",
            Role::Learner => "learner",
            Role::Planner => "planner",
            Role::Recorder => "recorder",
            Role::Evaluator => "evaluator",
            Role::RewardLearner => "reward-learner",
        })
    }
}

/// A run name must be one key chunk: letters, digits, '-', '_' and '.'.
pub fn check_run_name(run: &str) -> Result<(), String> {
    if run.is_empty()
        || run.len() > 128
        || !run
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
    {
        return Err(format!(
            "run name {run:?} must be 1-128 characters of letters, digits, '-', '_' or '.'"
        ));
    }
    Ok(())
}

impl Keys {
    pub fn new(run: &str) -> Result<Self, String> {
        check_run_name(run)?;
        Ok(Keys {
            prefix: format!("saferl/{run}"),
        })
    }
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
    pub fn run(&self) -> &str {
        &self.prefix["saferl/".len()..]
    }
    /// Every key of the run.
    pub fn all(&self) -> String {
        format!("{}/**", self.prefix)
    }
    pub fn spec(&self, actor: u32) -> String {
        format!("{}/spec/{actor}", self.prefix)
    }
    pub fn specs(&self) -> String {
        format!("{}/spec/*", self.prefix)
    }
    pub fn exp(&self, actor: u32) -> String {
        format!("{}/exp/{actor}", self.prefix)
    }
    pub fn exps(&self) -> String {
        format!("{}/exp/*", self.prefix)
    }
    pub fn episode(&self, actor: u32) -> String {
        format!("{}/episode/{actor}", self.prefix)
    }
    pub fn episodes(&self) -> String {
        format!("{}/episode/*", self.prefix)
    }
    pub fn weights(&self, net: &str) -> String {
        format!("{}/weights/{net}", self.prefix)
    }
    /// The transitions the learner consumed, in its order, forwarded to a
    /// reward learner of its own: copies of `exp/*`, never recorded twice.
    pub fn consumed(&self) -> String {
        format!("{}/consumed", self.prefix)
    }
    /// A model's whole state, from the process that trains it to those
    /// that follow it (a reward learner's to the policy learner).
    pub fn model_state(&self, model: &str) -> String {
        format!("{}/state/{model}", self.prefix)
    }
    /// Model transitions a planner met while planning (LOOP's replay
    /// augmentation, thesis 2.5.4).
    pub fn imagined(&self, planner: u32) -> String {
        format!("{}/imagined/{planner}", self.prefix)
    }
    pub fn all_imagined(&self) -> String {
        format!("{}/imagined/*", self.prefix)
    }
    pub fn plan(&self) -> String {
        format!("{}/plan", self.prefix)
    }
    pub fn metrics(&self, role: Role, id: u32) -> String {
        format!("{}/metrics/{role}/{id}", self.prefix)
    }
    pub fn ack(&self, actor: u32) -> String {
        format!("{}/control/ack/{actor}", self.prefix)
    }
    /// An on-policy learner's collection request to the actors.
    pub fn collect(&self) -> String {
        format!("{}/control/collect", self.prefix)
    }
    /// The learner's evaluation requests to the evaluator.
    pub fn eval_requests(&self) -> String {
        format!("{}/control/eval", self.prefix)
    }
    /// An evaluator's answers.
    pub fn evaluation(&self, evaluator: u32) -> String {
        format!("{}/eval/{evaluator}", self.prefix)
    }
    pub fn evaluations(&self) -> String {
        format!("{}/eval/*", self.prefix)
    }
    pub fn stop(&self) -> String {
        format!("{}/control/stop", self.prefix)
    }
    pub fn alive(&self, role: Role, id: u32) -> String {
        format!("{}/alive/{role}/{id}", self.prefix)
    }
    /// Every liveliness token of one role.
    pub fn alive_any(&self, role: Role) -> String {
        format!("{}/alive/{role}/*", self.prefix)
    }
    /// The actor id at the end of an actor's key (`.../exp/3` -> 3).
    pub fn actor_of(key: &str) -> Option<u32> {
        key.rsplit('/').next()?.parse().ok()
    }

    /// Reject a message whose `actor` field disagrees with the key it came on
    /// (a forged or misrouted message).
    pub fn check_actor(key: &str, actor: u32) -> Result<(), crate::WireError> {
        match Self::actor_of(key) {
            Some(id) if id == actor => Ok(()),
            _ => Err(crate::WireError::Dimensions(format!(
                "message from actor {actor} on key {key}"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_names() {
        let k = Keys::new("exp-1").unwrap();
        assert_eq!(k.exp(3), "saferl/exp-1/exp/3");
        assert_eq!(k.weights("actor"), "saferl/exp-1/weights/actor");
        assert_eq!(
            k.metrics(Role::Learner, 0),
            "saferl/exp-1/metrics/learner/0"
        );
        assert_eq!(k.run(), "exp-1");
        for bad in ["", "a/b", "a*", "a b", "$x"] {
            assert!(Keys::new(bad).is_err(), "{bad:?}");
        }
    }
}
