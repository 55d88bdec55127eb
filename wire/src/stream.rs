//! Each actor's stream of transition batches, as a receiver checks it
//! before it learns from or records one: the id must be one of the run's
//! actors, the batch of a bounded size with actions in the unit box, its
//! sequence number the next one (a gap is counted as lost data, a number
//! already seen is a replay) and its `env_steps` grown by exactly the
//! batch's own length (plus what a gap can hold). A forged batch that
//! claims the run's whole budget, or 10^15 steps, is rejected rather than
//! ending the run or stalling it.
//!
//! A well-formed forgery that copies an actor's next numbers exactly is
//! not detectable here; against it the guard is zenoh's access control
//! (`saferl certs`: only actor i may put `exp/i`).

use std::collections::BTreeMap;

use crate::{TransitionBatch, WireError};

/// Most batches a gap may hold: zenoh's links are reliable, so a gap is a
/// lost link's queue, never thousands of batches.
pub const MAX_GAP: u64 = 64;

/// Actions are in the unit box (every policy head and the planner put them
/// there); this much rounding is allowed.
const ACTION_SLACK: f32 = 1e-5;

/// Where one actor's stream stands: its env steps at the last admitted
/// batch and the next sequence number.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StreamPoint {
    pub env_steps: u64,
    pub next_seq: u64,
}

/// Whether `actor` is one of a run's `actors` (ids 0..actors).
pub fn check_actor(actor: u32, actors: u32) -> Result<(), WireError> {
    if actor < actors {
        Ok(())
    } else {
        Err(WireError::Unauthorised(format!(
            "actor {actor}; the run has actors 0..{actors}"
        )))
    }
}

#[derive(Clone, Debug)]
pub struct ActorStreams {
    actors: u32,
    max_batch: usize,
    /// Whether an actor not seen yet starts at step 0 and sequence 0 (a
    /// learner that knows where every stream starts); otherwise its first
    /// batch sets where it stands (a recorder joining a resumed run).
    from_start: bool,
    /// The run's env-step budget: no actor's stream goes past it (by more
    /// than a batch).
    budget: u64,
    at: BTreeMap<u32, StreamPoint>,
    lost_batches: u64,
    lost_steps: u64,
}

impl ActorStreams {
    /// Streams of actors `0..actors`, batches of at most `max_batch`
    /// transitions, in a run of `budget` env steps.
    pub fn new(actors: u32, max_batch: usize, from_start: bool, budget: u64) -> Self {
        ActorStreams {
            actors,
            max_batch: max_batch.max(1),
            from_start,
            budget,
            at: BTreeMap::new(),
            lost_batches: 0,
            lost_steps: 0,
        }
    }

    /// An actor's stream goes on from `point` (a resumed run).
    pub fn resume(&mut self, actor: u32, point: StreamPoint) {
        self.at.insert(actor, point);
    }

    /// Batches and env steps that never arrived (sequence gaps), over all actors.
    pub fn lost(&self) -> (u64, u64) {
        (self.lost_batches, self.lost_steps)
    }

    /// Whether `actor` is one of the run's.
    pub fn check_actor(&self, actor: u32) -> Result<(), WireError> {
        check_actor(actor, self.actors)
    }

    /// Check `b` and, if it is its actor's next batch, move its stream on.
    pub fn admit(&mut self, b: &TransitionBatch) -> Result<(), WireError> {
        self.check_actor(b.actor)?;
        let len = b.len();
        if len == 0 || len > self.max_batch {
            return Err(WireError::Dimensions(format!(
                "a batch of {len} transitions (1 to {} in this run)",
                self.max_batch
            )));
        }
        if let Some(a) = b.action.iter().find(|a| a.abs() > 1.0 + ACTION_SLACK) {
            return Err(WireError::Dimensions(format!(
                "action {a} outside the unit box"
            )));
        }
        let (len, max) = (len as u64, self.max_batch as u64);
        let next = match (self.at.get(&b.actor), self.from_start) {
            (Some(p), _) => self.follow(b, *p, len, max)?,
            (None, true) => self.follow(b, StreamPoint::default(), len, max)?,
            (None, false) => {
                // Where it stands is this batch's word, within what its
                // sequence number and the run's budget allow.
                let most = b
                    .seq
                    .saturating_add(1)
                    .saturating_mul(max)
                    .min(self.budget.saturating_add(max));
                if b.env_steps < len || b.env_steps > most {
                    return Err(WireError::Dimensions(format!(
                        "batch {} of actor {} at env step {}: {len} to {most} possible",
                        b.seq, b.actor, b.env_steps
                    )));
                }
                if b.seq > 0 {
                    tracing::info!(
                        "joining actor {}'s stream at its batch {} (env step {})",
                        b.actor,
                        b.seq,
                        b.env_steps
                    );
                }
                StreamPoint {
                    env_steps: b.env_steps,
                    next_seq: b.seq + 1,
                }
            }
        };
        self.at.insert(b.actor, next);
        Ok(())
    }

    fn follow(
        &mut self,
        b: &TransitionBatch,
        p: StreamPoint,
        len: u64,
        max: u64,
    ) -> Result<StreamPoint, WireError> {
        if b.seq < p.next_seq {
            return Err(WireError::Unauthorised(format!(
                "batch {} of actor {} again (its next is {})",
                b.seq, b.actor, p.next_seq
            )));
        }
        let gap = b.seq - p.next_seq;
        if gap > MAX_GAP {
            return Err(WireError::Unauthorised(format!(
                "batch {} of actor {}, {gap} past its next (at most {MAX_GAP} may be lost)",
                b.seq, b.actor
            )));
        }
        // A lost batch held 1 to `max` transitions.
        let (least, most) = (len + gap, len + gap * max);
        let grown = b.env_steps.checked_sub(p.env_steps);
        if !grown.is_some_and(|g| (least..=most).contains(&g)) {
            return Err(WireError::Dimensions(format!(
                "batch {} of actor {} at env step {}: {len} transitions after step {} \
                 ({gap} lost between) reach step {} to {}",
                b.seq,
                b.actor,
                b.env_steps,
                p.env_steps,
                p.env_steps + least,
                p.env_steps + most
            )));
        }
        if gap > 0 {
            self.lost_batches += gap;
            self.lost_steps += b.env_steps - p.env_steps - len;
            tracing::warn!(
                actor = b.actor,
                lost_batches = gap,
                "transition batches of actor {} never arrived (sequence {}..{})",
                b.actor,
                p.next_seq,
                b.seq
            );
        }
        Ok(StreamPoint {
            env_steps: b.env_steps,
            next_seq: b.seq + 1,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(actor: u32, seq: u64, len: usize, env_steps: u64) -> TransitionBatch {
        let mut b = TransitionBatch::new(actor, 1, 1);
        for i in 0..len {
            b.push(&[0.0], &[0.5], 0.0, 0.0, &[0.0], false, false, 0, i as u64);
        }
        b.seq = seq;
        b.env_steps = env_steps;
        b
    }

    #[test]
    fn an_actors_batches_follow_one_another() {
        let mut s = ActorStreams::new(2, 50, true, 1_000_000);
        s.admit(&batch(0, 0, 50, 50)).unwrap();
        s.admit(&batch(1, 0, 20, 20)).unwrap();
        s.admit(&batch(0, 1, 50, 100)).unwrap();
        // Claiming the budget, or 10^15 steps, in one batch.
        for steps in [1_000_000, 1_000_000_000_000_000, 120, 149] {
            let e = s.admit(&batch(0, 2, 50, steps)).unwrap_err();
            assert_eq!(e.label(), "dimensions", "{e}");
        }
        // Replayed, unknown actor, empty, too large, out of the box.
        assert_eq!(
            s.admit(&batch(0, 1, 50, 150)).unwrap_err().label(),
            "unauthorised"
        );
        assert_eq!(
            s.admit(&batch(2, 0, 50, 50)).unwrap_err().label(),
            "unauthorised"
        );
        assert!(s.admit(&batch(0, 2, 0, 100)).is_err());
        assert!(s.admit(&batch(0, 2, 51, 151)).is_err());
        let mut wild = batch(0, 2, 50, 150);
        wild.action[3] = 1.5;
        assert!(s.admit(&wild).is_err());
        // The stream is where the last good batch left it.
        s.admit(&batch(0, 2, 50, 150)).unwrap();
        assert_eq!(s.lost(), (0, 0));
    }

    #[test]
    fn a_gap_is_counted_as_lost_and_bounded() {
        let mut s = ActorStreams::new(1, 50, true, 1_000_000);
        s.admit(&batch(0, 0, 50, 50)).unwrap();
        // Batches 1 and 2 (50 + 30 steps) lost.
        s.admit(&batch(0, 3, 50, 180)).unwrap();
        assert_eq!(s.lost(), (2, 80));
        // A gap holds at least a step per batch, at most a full batch each.
        assert!(s.admit(&batch(0, 6, 50, 231)).is_err());
        assert!(s.admit(&batch(0, 6, 50, 180 + 50 + 2 * 50 + 1)).is_err());
        assert!(s
            .admit(&batch(0, 5 + MAX_GAP, 50, 180 + 50 + MAX_GAP))
            .is_err());
        s.admit(&batch(0, 4, 50, 230)).unwrap();
        assert_eq!(s.lost(), (2, 80));
    }

    #[test]
    fn a_stream_joined_late_starts_where_its_first_batch_is() {
        let mut s = ActorStreams::new(1, 50, false, 100_000);
        // At most (seq + 1) full batches can lie behind it, and no more than the budget.
        assert!(s.admit(&batch(0, 9, 50, 1_000_000)).is_err());
        let mut late = ActorStreams::new(1, 50, false, 100_000);
        assert!(late.admit(&batch(0, 1 << 40, 50, 100_051)).is_err());
        late.admit(&batch(0, 1 << 40, 50, 100_000)).unwrap();
        s.admit(&batch(0, 9, 50, 500)).unwrap();
        s.admit(&batch(0, 10, 50, 550)).unwrap();
        assert!(s.admit(&batch(0, 11, 50, 550)).is_err());
        let mut resumed = ActorStreams::new(1, 50, true, 1_000_000);
        resumed.resume(
            0,
            StreamPoint {
                env_steps: 500,
                next_seq: 10,
            },
        );
        assert!(resumed.admit(&batch(0, 0, 50, 50)).is_err());
        resumed.admit(&batch(0, 10, 50, 550)).unwrap();
    }
}
