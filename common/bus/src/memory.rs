//! The in-memory bus: the same operations as Zenoh's, inside one process, no sockets. Tests drive
//! a node's loop with it; several `Bus::memory(&hub)` handles on one `MemoryHub` see each other
//! as peers on one network would. A put calls the matching subscribers' callbacks on the
//! putting thread, in declaration order (deterministic, no background threads).

use std::sync::{Arc, Mutex};

/// A subscriber's callback: key, payload.
pub(crate) type Callback = Arc<dyn Fn(&str, &[u8]) + Send + Sync>;
/// A newest-value slot behind a queryable.
pub(crate) type Slot = Arc<crate::newest::Newest<Vec<u8>>>;
/// Answers a query: its key and payload to the replies (Zenoh's queryables and the hub's).
pub type Responder = Arc<dyn Fn(&str, &[u8]) -> Vec<Vec<u8>> + Send + Sync>;

#[derive(Default)]
struct State {
    next_id: u64,
    subscribers: Vec<(u64, String, Callback)>,
    queryables: Vec<(u64, String, Slot)>,
    responders: Vec<(u64, String, Responder)>,
    tokens: Vec<(u64, String)>,
    /// Every put, for tests that count traffic.
    puts: u64,
}

/// One in-process network.
#[derive(Default)]
pub struct MemoryHub {
    state: Mutex<State>,
}

/// Whether key expression `pattern` (chunks split on `/`, `*` one chunk, `**` any number)
/// matches the concrete `key`.
pub fn key_matches(pattern: &str, key: &str) -> bool {
    fn go(p: &[&str], k: &[&str]) -> bool {
        match (p.first(), k.first()) {
            (None, None) => true,
            (Some(&"**"), _) => go(&p[1..], k) || (!k.is_empty() && go(p, &k[1..])),
            (Some(&"*"), Some(_)) => go(&p[1..], &k[1..]),
            (Some(a), Some(b)) => a == b && go(&p[1..], &k[1..]),
            _ => false,
        }
    }
    let p: Vec<&str> = pattern.split('/').collect();
    let k: Vec<&str> = key.split('/').collect();
    go(&p, &k)
}

impl MemoryHub {
    pub fn new() -> Arc<MemoryHub> {
        Arc::new(MemoryHub::default())
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A callback that panicked poisons nothing we rely on: the lists stay consistent.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn id(s: &mut State) -> u64 {
        s.next_id += 1;
        s.next_id
    }

    pub(crate) fn subscribe(&self, pattern: &str, cb: Callback) -> u64 {
        let mut s = self.lock();
        let id = Self::id(&mut s);
        s.subscribers.push((id, pattern.to_string(), cb));
        id
    }

    pub(crate) fn serve(&self, pattern: &str, slot: Slot) -> u64 {
        let mut s = self.lock();
        let id = Self::id(&mut s);
        s.queryables.push((id, pattern.to_string(), slot));
        id
    }

    pub(crate) fn respond(&self, pattern: &str, r: Responder) -> u64 {
        let mut s = self.lock();
        let id = Self::id(&mut s);
        s.responders.push((id, pattern.to_string(), r));
        id
    }

    /// The replies of every responder whose pattern matches `key` (called outside the lock).
    pub(crate) fn request(&self, key: &str, payload: &[u8]) -> Vec<Vec<u8>> {
        let rs: Vec<Responder> =
            self.lock().responders.iter().filter(|(_, p, _)| key_matches(p, key)).map(|(_, _, r)| r.clone()).collect();
        rs.iter().flat_map(|r| r(key, payload)).collect()
    }

    pub(crate) fn token(&self, key: &str) -> u64 {
        let mut s = self.lock();
        let id = Self::id(&mut s);
        s.tokens.push((id, key.to_string()));
        id
    }

    /// Withdraws a subscriber, queryable or token.
    pub(crate) fn remove(&self, id: u64) {
        let mut s = self.lock();
        s.subscribers.retain(|e| e.0 != id);
        s.queryables.retain(|e| e.0 != id);
        s.responders.retain(|e| e.0 != id);
        s.tokens.retain(|e| e.0 != id);
    }

    /// Delivers `bytes` to every subscriber whose pattern matches `key` (outside the lock, so a
    /// callback may put in turn).
    pub(crate) fn put(&self, key: &str, bytes: &[u8]) {
        let targets: Vec<Callback> = {
            let mut s = self.lock();
            s.puts += 1;
            s.subscribers.iter().filter(|(_, p, _)| key_matches(p, key)).map(|(_, _, cb)| cb.clone()).collect()
        };
        for cb in targets {
            cb(key, bytes);
        }
    }

    pub(crate) fn has_subscribers(&self, key: &str) -> bool {
        self.lock().subscribers.iter().any(|(_, p, _)| key_matches(p, key))
    }

    pub(crate) fn has_queryable(&self, key: &str) -> bool {
        self.lock().queryables.iter().any(|(_, p, _)| key_matches(p, key))
    }

    /// The values of the queryables that answer `key` (those holding one).
    pub(crate) fn query(&self, key: &str) -> Vec<Arc<Vec<u8>>> {
        let slots: Vec<Slot> =
            self.lock().queryables.iter().filter(|(_, p, _)| key_matches(p, key)).map(|(_, _, s)| s.clone()).collect();
        slots.iter().filter_map(|s| s.get()).collect()
    }

    /// Keys of the liveliness tokens `pattern` matches.
    pub(crate) fn tokens(&self, pattern: &str) -> Vec<String> {
        self.lock().tokens.iter().filter(|(_, k)| key_matches(pattern, k)).map(|(_, k)| k.clone()).collect()
    }

    /// Messages put so far on this hub.
    pub fn puts(&self) -> u64 {
        self.lock().puts
    }
}

#[cfg(test)]
mod tests {
    use super::key_matches;

    #[test]
    fn key_expressions_match_as_zenoh_does_for_concrete_keys() {
        assert!(key_matches("expo/transitions/*", "expo/transitions/actor-0"));
        assert!(!key_matches("expo/transitions/*", "expo/transitions/a/b"));
        assert!(!key_matches("expo/transitions/*", "expo/transitions"));
        assert!(key_matches("expo/**", "expo/metrics/learner"));
        assert!(key_matches("expo/**", "expo"));
        assert!(key_matches("expo/**/learner", "expo/metrics/learner"));
        assert!(!key_matches("expo/policy/weights", "expo/policy/weights2"));
        assert!(!key_matches("other/**", "expo/credit"));
    }
}
