//! The bounded outbox between the actor thread and its sender thread, which puts batches on the
//! bus, and holds them while no learner subscribes.

use crate::flow::{make_room, Room};
use bus::Publisher;
use node::cluster::Backpressure;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long the sender waits for a batch, or for a learner to subscribe, before looking again.
const SENDER_POLL: Duration = Duration::from_millis(50);
/// How long a blocked actor waits for room in the outbox before looking again.
const ROOM_POLL: Duration = Duration::from_millis(100);
/// How long the outbox may still drain to a learner after the actor stops.
const DRAIN: Duration = Duration::from_secs(1);

struct Queue {
    q: Mutex<VecDeque<(usize, Vec<u8>)>>,
    room: Condvar,
    ready: Condvar,
}

/// The outbox and its sender.
pub struct Outbox {
    queue: Arc<Queue>,
    cap: usize,
    policy: Backpressure,
    /// Transitions put on the bus.
    pub sent: Arc<AtomicU64>,
    done: Arc<AtomicBool>,
    sender: JoinHandle<()>,
}

/// What pushing a batch cost.
#[derive(Clone, Copy, Debug, Default)]
pub struct Pushed {
    /// Transitions dropped to make room (`drop-oldest`).
    pub dropped: u64,
    /// Time spent waiting for room (`block`).
    pub blocked: Duration,
}

impl Outbox {
    /// At most `cap` batches; a full outbox does what `policy` says.
    pub fn start(publisher: Publisher, cap: usize, policy: Backpressure) -> std::io::Result<Self> {
        let queue = Arc::new(Queue { q: Mutex::new(VecDeque::new()), room: Condvar::new(), ready: Condvar::new() });
        let sent = Arc::new(AtomicU64::new(0));
        let done = Arc::new(AtomicBool::new(false));
        let (ob, s, d) = (queue.clone(), sent.clone(), done.clone());
        let sender = std::thread::Builder::new().name("sender".into()).spawn(move || send(&ob, &publisher, &s, &d))?;
        Ok(Outbox { queue, cap, policy, sent, done, sender })
    }

    /// Batches waiting.
    pub fn len(&self) -> usize {
        self.queue.q.lock().map(|q| q.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Queues a batch of `n` transitions. While `block` waits for room, `waiting` is called
    /// (with the time blocked so far and the outbox's length) so the actor keeps reporting;
    /// `stop` ends the wait.
    pub fn push(
        &self,
        n: usize,
        bytes: Vec<u8>,
        stop: &AtomicBool,
        mut waiting: impl FnMut(Duration, usize),
    ) -> Pushed {
        let mut p = Pushed::default();
        let mut q = self.queue.q.lock().expect("outbox lock");
        loop {
            match make_room(&mut q, self.cap, self.policy) {
                Room::Free => break,
                Room::Dropped(n) => p.dropped += n,
                Room::Wait => {
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                    let t = Instant::now();
                    q = self.queue.room.wait_timeout(q, ROOM_POLL).expect("outbox lock").0;
                    p.blocked += t.elapsed();
                    waiting(p.blocked, q.len());
                }
            }
        }
        q.push_back((n, bytes));
        drop(q);
        self.queue.ready.notify_one();
        p
    }

    /// What is still queued goes out if a learner is there to take it (a second at most).
    pub fn drain(self) {
        self.done.store(true, Ordering::Relaxed);
        self.queue.ready.notify_all();
        let deadline = Instant::now() + DRAIN;
        while !self.sender.is_finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// The sender thread: holds batches while nobody subscribes, puts them (blocking when congested).
fn send(ob: &Queue, publisher: &Publisher, sent: &AtomicU64, done: &AtomicBool) {
    loop {
        let matching = publisher.has_subscribers();
        let item = {
            let q = ob.q.lock().expect("outbox lock");
            if q.is_empty() || !matching {
                if done.load(Ordering::Relaxed) {
                    return;
                }
                let _ = ob.ready.wait_timeout(q, SENDER_POLL);
                continue;
            }
            let mut q = q;
            q.pop_front()
        };
        ob.room.notify_all();
        if let Some((n, bytes)) = item {
            match publisher.put_bytes(bytes) {
                Ok(()) => {
                    sent.fetch_add(n as u64, Ordering::Relaxed);
                }
                Err(e) => tracing::warn!("publishing transitions: {e}"),
            }
        }
    }
}
