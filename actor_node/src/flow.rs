//! The actor's flow control, as plain arithmetic (no threads, no bus): credit from the learner
//! and what a full outbox does.

use node::cluster::Backpressure;
use std::collections::VecDeque;

/// Credit-based flow control. The learner broadcasts, per actor, how many of its steps the
/// current learner run has taken in, with a run id; the actor compares that with the steps it
/// produced. A run new to the actor (a learner restart, or an actor restarted under the same
/// name) counts what is in flight at that moment as taken, so counts of an earlier run or an
/// earlier actor cancel out.
#[derive(Clone, Debug, Default)]
pub struct Credit {
    /// (learner run id, offset from the learner's count to ours).
    run: Option<(u64, i64)>,
}

impl Credit {
    /// Steps acknowledged, given the newest credit (run id, the learner's count of our steps)
    /// and the steps produced so far.
    pub fn acked(&mut self, credit: Option<(u64, u64)>, produced: u64) -> i64 {
        match (credit, self.run) {
            (Some((id, n)), Some((rid, off))) if id == rid => n as i64 + off,
            (Some((id, n)), _) => {
                self.run = Some((id, produced as i64 - n as i64));
                produced as i64
            }
            (None, _) => 0,
        }
    }

    /// Whether the actor may make another batch: fewer than `in_flight + batch` steps are
    /// unacknowledged.
    pub fn may_step(&mut self, credit: Option<(u64, u64)>, produced: u64, in_flight: u64, batch: u64) -> bool {
        (produced as i64 - self.acked(credit, produced)) < (in_flight + batch) as i64
    }
}

/// What making room for one more batch in a full outbox did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Room {
    /// There is room.
    Free,
    /// The oldest batches were dropped (this many transitions).
    Dropped(u64),
    /// Full, and the policy is to wait.
    Wait,
}

/// Makes room for one more batch in `q` (at most `cap` batches of `(transitions, bytes)`) as
/// `policy` says.
pub fn make_room(q: &mut VecDeque<(usize, Vec<u8>)>, cap: usize, policy: Backpressure) -> Room {
    if q.len() < cap {
        return Room::Free;
    }
    match policy {
        Backpressure::Block => Room::Wait,
        Backpressure::DropOldest => {
            let mut dropped = 0;
            while q.len() >= cap.max(1) {
                match q.pop_front() {
                    Some((n, _)) => dropped += n as u64,
                    None => break,
                }
            }
            Room::Dropped(dropped)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credit_counts_the_current_run_and_forgives_an_earlier_one() {
        let mut c = Credit::default();
        // No learner yet: nothing acknowledged, so at most in_flight + batch steps go out.
        assert!(c.may_step(None, 0, 64, 32));
        assert!(c.may_step(None, 95, 64, 32));
        assert!(!c.may_step(None, 96, 64, 32));
        // A learner run appears having counted 10 of our steps: all 96 in flight count as taken.
        assert_eq!(c.acked(Some((7, 10)), 96), 96);
        assert!(c.may_step(Some((7, 10)), 96 + 95, 64, 32));
        assert!(!c.may_step(Some((7, 10)), 96 + 96, 64, 32));
        // The same run takes in 50 more: 50 more may go out.
        assert_eq!(c.acked(Some((7, 60)), 192), 146);
        // The learner restarts (new run id, its count back at 0): the new run starts even.
        assert_eq!(c.acked(Some((9, 0)), 200), 200);
        assert_eq!(c.acked(Some((9, 32)), 232), 232);
    }

    #[test]
    fn a_full_outbox_drops_the_oldest_or_waits() {
        let mut q: VecDeque<(usize, Vec<u8>)> = (0..3).map(|i| (10 + i, vec![i as u8])).collect();
        assert_eq!(make_room(&mut q, 4, Backpressure::Block), Room::Free);
        assert_eq!(make_room(&mut q, 3, Backpressure::Block), Room::Wait);
        assert_eq!(q.len(), 3, "block keeps every batch");
        assert_eq!(make_room(&mut q, 3, Backpressure::DropOldest), Room::Dropped(10));
        assert_eq!(q.front().map(|b| b.0), Some(11), "the oldest went");
        assert_eq!(make_room(&mut q, 1, Backpressure::DropOldest), Room::Dropped(11 + 12));
        assert!(q.is_empty());
    }
}
